//! `bex bench explorer`: what the controller in the training loop costs, as a table.
//!
//! Trains the same `sac-be` run (a config file's keys over the defaults, one seed) with each
//! explorer in turn (float: the host's rule; int8: the controller in this process; pil: the
//! controller firmware under QEMU) and prints each one's environment steps per second over the
//! run (evaluation excluded, the firmware build before it too), that rate against the float
//! explorer's, the pushes' share of the wall time, and per push the file, the bytes on the wire
//! and the time they would take on a serial line at 115 200 and 921 600 baud and over USB full
//! speed (computed from the bytes), beside the push time measured. Runs go to a temporary
//! folder, removed afterwards.
use anyhow::{Context, Result};

use crate::config::{Algo, Config};
use crate::robot::{Explorer, RobotSpec, read_pushes};
use crate::run::RunDir;
use crate::train::{self, Options, Progress};

/// USB full speed's most bulk payload per second: 19 packets of 64 bytes per 1 ms frame (a CDC
/// virtual COM port's ceiling; real links reach less).
const USB_FS_BYTES_PER_S: f64 = 19.0 * 64.0 * 1000.0;

#[derive(clap::Args)]
pub struct ExplorerArgs {
    /// Task to train on.
    #[arg(long, default_value = "InvertedPendulum-v4")]
    task: String,
    /// TOML file with config keys over the defaults (e.g. studies/robot/config.toml, the
    /// robot-sized networks of the evidence runs).
    #[arg(long)]
    config: Option<std::path::PathBuf>,
    /// Environment steps of each run (learning starts at 100).
    #[arg(long, default_value_t = 3000)]
    steps: u64,
    /// Steps between pushes (K).
    #[arg(long, default_value_t = 1000)]
    push_every: u64,
    /// Explorers to measure, in order (repeat the flag) [default: float, int8, pil].
    #[arg(long = "explorer")]
    explorers: Vec<Explorer>,
    /// The microcontroller's clock, MHz (ticks' instructions to time).
    #[arg(long, default_value_t = 168.0)]
    mcu_mhz: f64,
    /// Seed of the runs.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

struct Measured {
    explorer: Explorer,
    steps_per_s: f64,
    wall_s: f64,
    pushes: Vec<crate::robot::PushRecord>,
    tick_us: Option<f64>,
}

pub fn run(args: ExplorerArgs) -> Result<()> {
    anyhow::ensure!(
        args.steps > 200 && args.push_every >= 1,
        "--steps must exceed 200 and --push-every be at least 1"
    );
    let mut config = Config::default();
    if let Some(path) = &args.config {
        let text = crate::preflight::read_text_bounded(path, crate::preflight::MAX_TEXT_INPUT)
            .with_context(|| format!("cannot read {}", path.display()))?;
        config = config.merge_toml(&text, &path.display().to_string())?;
    }
    config.task = args.task.clone();
    config.algo = Algo::SacBe;
    config.seed = args.seed;
    config.steps = args.steps;
    config.eval_every = args.steps;
    config.eval_episodes = 1;
    config.checkpoint_every = args.steps;
    config.validate()?;
    let explorers = if args.explorers.is_empty() {
        vec![Explorer::Float, Explorer::Int8, Explorer::Pil]
    } else {
        args.explorers.clone()
    };
    tch::set_num_threads(1);
    tch::set_num_interop_threads(1);
    let root = std::env::temp_dir().join(format!("bex-bench-explorer-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    std::fs::create_dir_all(&root)?;
    let mut rows = Vec::new();
    for explorer in &explorers {
        eprintln!("bex bench explorer: {explorer} ...");
        let measured = measure(&root, &config, explorer, &args);
        let measured = match measured {
            Ok(m) => m,
            Err(e) => {
                let _ = std::fs::remove_dir_all(&root);
                return Err(e.context(format!("--explorer {explorer}")));
            }
        };
        rows.push(measured);
    }
    let _ = std::fs::remove_dir_all(&root);
    print_table(&config, &args, &rows);
    Ok(())
}

fn measure(
    root: &std::path::Path,
    config: &Config,
    explorer: &Explorer,
    args: &ExplorerArgs,
) -> Result<Measured> {
    let dir = root.join(explorer.to_string().replace([':', '/'], "-"));
    let run = RunDir::create(&dir, config)?;
    let mut options = Options::new(tch::Device::Cpu, Progress::Silent, None);
    if *explorer != Explorer::Float {
        options.robot = Some(RobotSpec {
            push_every: args.push_every,
            mcu_mhz: args.mcu_mhz,
            ..RobotSpec::new(explorer.clone())
        });
    }
    train::train(&run, &options)?;
    drop(run);
    let rows = crate::metrics::read(&dir.join("metrics.csv"))?;
    let row = rows.last().context("the run wrote no metrics row")?;
    let (pushes, tick_us) = if *explorer == Explorer::Float {
        (Vec::new(), None)
    } else {
        let columns = crate::metrics::read_robot(&dir.join("metrics.csv"))?;
        (
            read_pushes(&dir)?,
            columns.last().and_then(|c| c.tick_us_mean),
        )
    };
    Ok(Measured {
        explorer: explorer.clone(),
        steps_per_s: row.steps_per_s,
        wall_s: config.steps as f64 / row.steps_per_s,
        pushes,
        tick_us,
    })
}

fn print_table(config: &Config, args: &ExplorerArgs, rows: &[Measured]) {
    println!(
        "{} sac-be, {} steps, hidden {:?}, ensemble {} x {:?}, N = {}, a push every {} steps; \
         one torch thread",
        config.task,
        config.steps,
        config.hidden.0,
        config.members,
        config.model_hidden.0,
        config.candidates,
        args.push_every
    );
    println!();
    println!(
        "| explorer | steps/s | vs float | tick us (controller clock) | pushes | push s, mean | pushes' share of wall |"
    );
    println!("|---|---:|---:|---:|---:|---:|---:|");
    let float = rows
        .iter()
        .find(|r| r.explorer == Explorer::Float)
        .map(|r| r.steps_per_s);
    for r in rows {
        let ok: Vec<_> = r.pushes.iter().filter(|p| p.outcome == "ok").collect();
        let push_s: f64 = ok.iter().map(|p| p.seconds).sum();
        let mean = (!ok.is_empty()).then(|| push_s / ok.len() as f64);
        println!(
            "| {} | {:.1} | {} | {} | {} | {} | {} |",
            r.explorer,
            r.steps_per_s,
            float.map_or("-".into(), |f| format!(
                "{:.0} %",
                100.0 * r.steps_per_s / f
            )),
            r.tick_us.map_or("-".into(), |t| format!("{t:.0}")),
            ok.len(),
            mean.map_or("-".into(), |m| format!("{m:.3}")),
            mean.map_or("-".into(), |_| format!(
                "{:.1} %",
                100.0 * push_s / r.wall_s
            )),
        );
    }
    let Some(push) = rows
        .iter()
        .flat_map(|r| &r.pushes)
        .find(|p| p.outcome == "ok")
    else {
        return;
    };
    let measured: Vec<String> = rows
        .iter()
        .filter_map(|r| {
            let ok: Vec<_> = r.pushes.iter().filter(|p| p.outcome == "ok").collect();
            let n = ok.len() as f64;
            (!ok.is_empty()).then(|| {
                let total: f64 = ok.iter().map(|p| p.seconds).sum();
                let export: f64 = ok.iter().map(|p| p.export_seconds).sum();
                format!(
                    "{}: {:.3} s measured ({:.3} s of it the export)",
                    r.explorer,
                    total / n,
                    export / n
                )
            })
        })
        .collect();
    println!();
    println!(
        "One push: {} bytes of model, {} bytes on the wire (frames included).",
        push.file_bytes, push.wire_bytes
    );
    println!();
    println!("| link | seconds per push (from the bytes) |");
    println!("|---|---:|");
    for baud in [115_200u32, 921_600] {
        println!(
            "| serial {baud} baud, 8N1 | {:.3} |",
            firmware_sim::robot::serial_seconds(push.wire_bytes, baud)
        );
    }
    println!(
        "| USB full speed (bulk ceiling, 1.216 MB/s) | {:.3} |",
        push.wire_bytes as f64 / USB_FS_BYTES_PER_S
    );
    for m in measured {
        println!("| {m} | |");
    }
}
