//! The weights-file sizes of the MuJoCo tasks a board may run, for choosing its push slots:
//! random networks (the size depends on the dims only), two hidden layers each, 5 members, N = 32, exported with
//! `bex_core::export::build`.
//!
//! `cargo run -p bex-core --features std --example model_sizes` prints a Markdown table
//! (`core-nostd/board-stm32f4/README.md` quotes it).

use bex_core::export::{FloatActor, FloatEnsemble, ModelSpec, build};
use bex_core::{Rng, SelectionParams};

fn main() {
    println!("| task | D | A | actor | ensemble | file bytes |");
    println!("|---|---|---|---|---|---|");
    for (task, obs, actions) in [("InvertedPendulum-v4", 4, 1), ("Hopper-v4", 11, 3)] {
        for actor_width in [256, 64, 32] {
            for members_width in [200, 64, 32] {
                let mut rng = Rng::new(1);
                let actor = FloatActor::random(obs, &[actor_width; 2], actions, &mut rng);
                let ensemble =
                    FloatEnsemble::random(5, obs, &[members_width; 2], actions, &mut rng);
                let calibration: Vec<f32> = (0..64 * obs).map(|_| rng.normal()).collect();
                let selection = SelectionParams {
                    candidates: 32,
                    ..SelectionParams::default()
                };
                let spec = ModelSpec::unit(task, &actor, Some(&ensemble), selection, &calibration);
                let bytes = match build(&spec) {
                    Ok(built) => built.bytes.len().to_string(),
                    Err(e) => format!("export failed: {e}"),
                };
                println!(
                    "| {task} | {obs} | {actions} | {actor_width}-{actor_width} | 5 x {members_width}-{members_width} | {bytes} |"
                );
            }
        }
    }
}
