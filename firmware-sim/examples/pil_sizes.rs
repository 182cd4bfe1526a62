//! Benchmark: instructions per control tick on the emulated Cortex-M4 for a grid of ensemble
//! widths and candidate counts, in closed loop with MuJoCo, and which of them fit a control period.
//!
//! ```text
//! cargo run -p firmware-sim --example pil_sizes -- \
//!     [--task HalfCheetah-v4] [--hidden 64,128,256] [--candidates 32,100] [--members 5] \
//!     [--actor 256,256] [--ticks 30] [--mcu-mhz 168] [--period-ms 50]
//! ```
//!
//! Each grid point is a synthetic model (random weights: a tick's cost depends on shapes, not
//! values) with its own firmware build (fat LTO, seconds to a minute each; the host build's
//! profile does not matter, only instructions on the target are counted). A bounded tick costs
//! the actor plus N candidates through M members, so instructions are affine in N; the last
//! table solves that line for the largest N that fits the period at each width.

use anyhow::{Context, Result, bail};
use bex_core::Mode;
use firmware_sim::closed_loop::{Episode, run_episode};
use firmware_sim::pil;
use firmware_sim::stats::Summary;
use firmware_sim::synthetic::{Shape, model};

struct Options {
    task: String,
    hidden: Vec<usize>,
    candidates: Vec<u16>,
    members: usize,
    actor: Vec<usize>,
    ticks: usize,
    mcu_mhz: f64,
    period_ms: f64,
}

fn list<T: std::str::FromStr>(text: &str) -> Result<Vec<T>> {
    text.split(',')
        .map(|v| {
            v.trim()
                .parse()
                .map_err(|_| anyhow::anyhow!("not a number: {v:?}"))
        })
        .collect()
}

fn options() -> Result<Options> {
    let mut o = Options {
        task: "HalfCheetah-v4".into(),
        hidden: vec![64, 128, 256],
        candidates: vec![32, 100],
        members: 5,
        actor: vec![256, 256],
        ticks: 30,
        mcu_mhz: 168.0,
        period_ms: 50.0,
    };
    let mut args = std::env::args().skip(1);
    while let Some(flag) = args.next() {
        let value = args
            .next()
            .with_context(|| format!("{flag} needs a value"))?;
        match flag.as_str() {
            "--task" => o.task = value,
            "--hidden" => o.hidden = list(&value)?,
            "--candidates" => o.candidates = list(&value)?,
            "--members" => o.members = value.parse()?,
            "--actor" => o.actor = list(&value)?,
            "--ticks" => o.ticks = value.parse()?,
            "--mcu-mhz" => o.mcu_mhz = value.parse()?,
            "--period-ms" => o.period_ms = value.parse()?,
            _ => bail!("unknown flag {flag}"),
        }
    }
    Ok(o)
}

/// One grid point's measurements.
struct Point {
    hidden: usize,
    candidates: u16,
    bytes: usize,
    mean: Summary,
    bounded: Summary,
}

fn costs(episode: &Episode) -> Summary {
    let all: Vec<f64> = episode.costs.iter().map(|&c| c as f64).collect();
    Summary::of(&all).expect("an episode runs at least one tick")
}

fn main() -> Result<()> {
    let o = options()?;
    let qemu = pil::check_qemu()?;
    let mut task = bex_tasks::make(&o.task)?;
    let info = task.info().clone();
    let work = std::env::temp_dir().join(format!("bex-pil-sizes-{}", std::process::id()));
    std::fs::create_dir_all(&work)?;
    let mut points = Vec::new();
    for &hidden in &o.hidden {
        for &candidates in &o.candidates {
            let mut shape = Shape::for_task(&info);
            shape.actor_hidden = o.actor.clone();
            shape.ensemble = Some((o.members, vec![hidden, hidden]));
            shape.selection.candidates = candidates;
            let bytes = model(&shape, 1)?;
            let path = work.join(format!("h{hidden}-n{candidates}.bexq"));
            std::fs::write(&path, &bytes)?;
            let image = pil::build_firmware(&path)?;
            let mut run = |mode: Mode| -> Result<Summary> {
                let mut session =
                    pil::Session::start(&qemu, &image, mode, info.obs_dim, info.action_dim)?;
                Ok(costs(&run_episode(&mut task, &mut session, 0, 0, o.ticks)?))
            };
            let mean = run(Mode::Mean)?;
            let bounded = run(Mode::Bounded)?;
            points.push(Point {
                hidden,
                candidates,
                bytes: bytes.len(),
                mean,
                bounded,
            });
        }
    }
    std::fs::remove_dir_all(&work)?;

    let budget = o.period_ms * 1e3 * o.mcu_mhz;
    let actor = o
        .actor
        .iter()
        .map(ToString::to_string)
        .collect::<Vec<_>>()
        .join("-");
    println!(
        "{} (D = {}, A = {}), actor {actor}, ensemble {} x [h, h]; Cortex-M4 under QEMU (-icount shift=0), \
         {} ticks per mode; {:.0} instructions = {} ms at {} MHz",
        o.task, info.obs_dim, info.action_dim, o.members, o.ticks, budget, o.period_ms, o.mcu_mhz
    );
    println!();
    println!(
        "{:>5} {:>5} {:>9} {:>7} {:>14} {:>14} {:>11} {:>7}",
        "h", "N", "file B", "mode", "instr p50", "instr max", "ms @ MHz", "fits"
    );
    for p in &points {
        for (mode, target) in [("mean", &p.mean), ("bounded", &p.bounded)] {
            let ms = target.max / o.mcu_mhz / 1e3;
            println!(
                "{:>5} {:>5} {:>9} {:>7} {:>14.0} {:>14.0} {:>11.2} {:>7}",
                p.hidden,
                p.candidates,
                p.bytes,
                mode,
                target.p50,
                target.max,
                ms,
                if ms <= o.period_ms { "yes" } else { "no" },
            );
        }
    }
    println!();
    println!(
        "largest N whose bounded tick fits {} ms at {} MHz (instructions affine in N, fitted per h):",
        o.period_ms, o.mcu_mhz
    );
    for &hidden in &o.hidden {
        let at: Vec<&Point> = points.iter().filter(|p| p.hidden == hidden).collect();
        let (Some(first), Some(last)) = (at.first(), at.last()) else {
            continue;
        };
        if first.candidates == last.candidates {
            continue;
        }
        let per_candidate = (last.bounded.max - first.bounded.max)
            / (f64::from(last.candidates) - f64::from(first.candidates));
        let fixed = first.bounded.max - per_candidate * f64::from(first.candidates);
        let n_max = ((budget - fixed) / per_candidate).floor().max(0.0);
        println!(
            "  h = {hidden:>4}: {per_candidate:>9.0} instructions per candidate, {fixed:>9.0} fixed -> N <= {n_max:.0}"
        );
    }
    Ok(())
}
