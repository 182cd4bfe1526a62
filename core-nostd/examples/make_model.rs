//! Writes a weights file of randomly initialised networks (for benchmarks and on-target tests).
//!
//! `cargo run -p bex-core --features std --example make_model -- OUT [obs=17] [actions=6]
//! [hidden=64] [model_hidden=HIDDEN] [layers=2] [members=5] [candidates=32] [draws=5] [gumbel=0] [seed=1]`
//!
//! `hidden` is the actor's width, `model_hidden` each ensemble member's (default: the same);
//! `bex export`'s defaults are `hidden=256 model_hidden=128`.
//!
//! Calibration observations are standard normal; the quantisation report goes to stderr.
//! `gumbel=1` draws with the Gumbel race (`bex export`'s default), 0 by inverse CDF.

use bex_core::export::{FloatActor, FloatEnsemble, ModelSpec, build};
use bex_core::{Rng, Sampler, SelectionParams};
use std::io::Write;
use std::process::ExitCode;

fn main() -> ExitCode {
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(message) => {
            eprintln!("make_model: {message}");
            ExitCode::FAILURE
        }
    }
}

fn run() -> Result<(), String> {
    let mut args = std::env::args().skip(1);
    let out = args.next().ok_or("usage: make_model OUT [obs=17] [actions=6] [hidden=64] [model_hidden=HIDDEN] [layers=2] [members=5] [candidates=32] [draws=5] [gumbel=0] [seed=1]")?;
    let (
        mut obs,
        mut actions,
        mut hidden,
        mut model_hidden,
        mut layers,
        mut members,
        mut candidates,
        mut draws,
        mut gumbel,
        mut seed,
    ) = (17, 6, 64, None, 2, 5, 32, 5, 0, 1);
    for arg in args {
        let (key, value) = arg
            .split_once('=')
            .ok_or(format!("`{arg}` is not key=value"))?;
        let value: usize = value
            .parse()
            .map_err(|_| format!("`{arg}`: value is not a non-negative integer"))?;
        match key {
            "obs" => obs = value,
            "actions" => actions = value,
            "hidden" => hidden = value,
            "model_hidden" => model_hidden = Some(value),
            "layers" => layers = value,
            "members" => members = value,
            "candidates" => candidates = value,
            "draws" => draws = value,
            "gumbel" => gumbel = value,
            "seed" => seed = value,
            _ => return Err(format!("unknown key `{key}`")),
        }
    }
    let mut rng = Rng::new(seed as u64);
    let widths = vec![hidden; layers];
    let model_widths = vec![model_hidden.unwrap_or(hidden); layers];
    let actor = FloatActor::random(obs, &widths, actions, &mut rng);
    let ensemble = (members > 0)
        .then(|| FloatEnsemble::random(members, obs, &model_widths, actions, &mut rng));
    let calibration: Vec<f32> = (0..512 * obs).map(|_| rng.normal()).collect();
    let (zeros, ones) = (vec![0.0; obs], vec![1.0; obs]);
    let selection = SelectionParams {
        candidates: u16::try_from(candidates).map_err(|_| "candidates must fit in u16")?,
        draws: u16::try_from(draws).map_err(|_| "draws must fit in u16")?,
        sampler: match gumbel {
            0 => Sampler::InverseCdf,
            1 => Sampler::Gumbel,
            _ => {
                return Err(format!(
                    "gumbel={gumbel}: 0 (inverse CDF) or 1 (the Gumbel race)"
                ));
            }
        },
        ..SelectionParams::default()
    };
    let spec = ModelSpec {
        task: "random",
        obs_dim: obs,
        action_dim: actions,
        actor: &actor,
        ensemble: ensemble.as_ref(),
        obs_mean: &zeros,
        obs_std: &ones,
        delta_mean: &zeros,
        delta_std: &ones,
        action_scale: &vec![1.0; actions],
        action_bias: &vec![0.0; actions],
        selection,
        calibration: &calibration,
    };
    let built = build(&spec).map_err(|e| e.to_string())?;
    eprintln!("{}", built.report);
    // Atomic write: a temporary file in the same folder, synced, then renamed over OUT.
    let tmp = format!("{out}.tmp");
    let mut file = std::fs::File::create(&tmp).map_err(|e| format!("{tmp}: {e}"))?;
    file.write_all(&built.bytes)
        .and_then(|()| file.sync_all())
        .map_err(|e| format!("{tmp}: {e}"))?;
    std::fs::rename(&tmp, &out).map_err(|e| format!("{out}: {e}"))?;
    eprintln!("wrote {out} ({} bytes)", built.bytes.len());
    Ok(())
}
