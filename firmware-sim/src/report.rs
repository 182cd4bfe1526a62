//! The run's report: what the JSON file holds and how the human table reads.
//!
//! Owns presentation only. Numbers are computed by the closed loop and [`crate::stats`]; this
//! module must never derive a verdict of its own beyond reading the fields (see
//! [`Report::verdict`]).

use crate::error::ExitCode;
use crate::stats::Summary;
use bex_core::Mode;
use serde::Serialize;
use std::fmt;

/// Everything one firmware-sim run measured.
#[derive(Clone, Debug, Serialize)]
pub struct Report {
    /// The weights file.
    pub model: ModelSummary,
    /// The MuJoCo task it ran against.
    pub task: TaskSummary,
    /// Mean (deterministic) or bounded (exploring) ticks.
    pub mode: Mode,
    /// Episode `k` used seed `seed + k` for the task and the controller's PRNG.
    pub seed: u64,
    /// The deadline every tick is held to, microseconds (the task's control period by default).
    pub deadline_us: f64,
    /// One row per episode.
    pub episodes: Vec<EpisodeRow>,
    /// The native controller's per-tick latency on this host.
    pub native: NativeSummary,
    /// The emulated firmware's cost, with `--pil`.
    pub pil: Option<PilSummary>,
    /// The board's cost and the serial round trip, with `--hil`.
    pub hil: Option<HilSummary>,
    /// The float policy on the same seeds and observations, with `--compare`.
    pub float: Option<FloatSummary>,
}

/// The weights file's identity and shape.
#[derive(Clone, Debug, Serialize)]
pub struct ModelSummary {
    /// Where it was read from.
    pub path: String,
    /// File size in bytes.
    pub bytes: usize,
    /// The task id stored in the file.
    pub task: String,
    /// Observation dimension.
    pub obs_dim: usize,
    /// Action dimension.
    pub action_dim: usize,
    /// Actor hidden widths.
    pub actor_hidden: Vec<usize>,
    /// Ensemble members (0: actor only).
    pub members: usize,
    /// Each member's hidden widths.
    pub ensemble_hidden: Vec<usize>,
    /// Candidates N of bounded mode.
    pub candidates: u16,
    /// Draws S of bounded mode.
    pub draws: u16,
}

/// The task run.
#[derive(Clone, Debug, Serialize)]
pub struct TaskSummary {
    /// Gymnasium id.
    pub id: String,
    /// Control period in seconds (`frame_skip * timestep`).
    pub dt_s: f64,
    /// Time limit in ticks.
    pub max_episode_steps: usize,
}

/// One episode.
#[derive(Clone, Debug, Serialize)]
pub struct EpisodeRow {
    /// Task and PRNG seed.
    pub seed: u64,
    /// Ticks run.
    pub steps: usize,
    /// Ended by termination rather than the time limit.
    pub terminated: bool,
    /// The quantised controller's return (native).
    #[serde(rename = "return")]
    pub ret: f64,
    /// The emulated firmware's return on the same seed, with `--pil`.
    pub pil_return: Option<f64>,
    /// The float policy's return on the same seed, with `--compare`.
    pub float_return: Option<f64>,
}

/// Native latency against the deadline.
#[derive(Clone, Debug, Serialize)]
pub struct NativeSummary {
    /// Per-tick wall time of the core call, microseconds.
    pub latency_us: Summary,
    /// Ticks over the deadline.
    pub missed_ticks: usize,
    /// With `--deadline-us` in bounded mode: how many candidates the ticks scored.
    pub candidates: Option<CandidateCounts>,
}

/// The distribution of `N'`, the candidates deadline-aware bounded ticks scored.
#[derive(Clone, Debug, Serialize)]
pub struct CandidateCounts {
    /// `N`, the candidates every tick drew.
    pub of: u16,
    /// Fewest, median and most scored.
    pub min: usize,
    pub p50: usize,
    pub max: usize,
    /// `[N', ticks]` for each `N'` that occurred, ascending.
    pub ticks: Vec<[usize; 2]>,
}

impl CandidateCounts {
    /// The counts of `used` (one entry per tick, at least one).
    pub fn of(used: &[usize], of: u16) -> Self {
        let mut sorted = used.to_vec();
        sorted.sort_unstable();
        let mut ticks: Vec<[usize; 2]> = Vec::new();
        for &n in &sorted {
            match ticks.last_mut() {
                Some(last) if last[0] == n => last[1] += 1,
                _ => ticks.push([n, 1]),
            }
        }
        Self {
            of,
            min: sorted.first().copied().unwrap_or(0),
            p50: sorted.get(sorted.len() / 2).copied().unwrap_or(0),
            max: sorted.last().copied().unwrap_or(0),
            ticks,
        }
    }
}

/// The emulated Cortex-M4's cost and its agreement with the native controller.
#[derive(Clone, Debug, Serialize)]
pub struct PilSummary {
    /// The firmware image run.
    pub firmware: String,
    /// Clock the implied time assumes, MHz.
    pub mcu_mhz: f64,
    /// Instructions per tick (QEMU `-icount shift=0`).
    pub instructions: Summary,
    /// `instructions / mcu_mhz`, microseconds (one instruction per cycle).
    pub implied_us: Summary,
    /// Ticks whose implied time is over the deadline.
    pub missed_ticks: usize,
    /// Ticks (compared up to the shorter of the two episodes) whose action differs in any bit.
    pub action_mismatches: usize,
    /// Every episode's PIL return equals its native return exactly.
    pub returns_equal: bool,
}

/// The real board's cost, the serial link's, and the board's agreement with the native controller.
#[derive(Clone, Debug, Serialize)]
pub struct HilSummary {
    /// The serial device.
    pub device: String,
    /// Its line rate.
    pub baud: u32,
    /// The board's core clock the cycle counts are converted with, MHz (`--mcu-mhz`).
    pub mcu_mhz: f64,
    /// Core cycles per tick the board counted around `Controller::act` (DWT cycle counter;
    /// instructions when the board is QEMU).
    pub cycles: Summary,
    /// `cycles / mcu_mhz`: the tick's compute time on the board, microseconds.
    pub board_us: Summary,
    /// Host-measured time from sending a tick's observation to having its action, microseconds:
    /// the board's compute plus both frames on the line plus the USB and OS latency.
    pub round_trip_us: Summary,
    /// Ticks whose on-board time is over the deadline.
    pub missed_ticks: usize,
    /// Ticks whose round trip is over the deadline (what a controller on the host side of this
    /// serial link would miss; not part of the verdict).
    pub round_trips_over_deadline: usize,
    /// Each episode's return with the board in the loop.
    pub returns: Vec<f64>,
    /// Ticks whose action differs in any bit from the native controller's.
    pub action_mismatches: usize,
    /// Every episode's board return equals its native return exactly.
    pub returns_equal: bool,
}

/// The float policy against the quantised one.
#[derive(Clone, Debug, Serialize)]
pub struct FloatSummary {
    /// Where the float policy came from.
    pub source: String,
    /// Mean float return over the episodes.
    pub mean_return: f64,
    /// Ticks compared.
    pub ticks: usize,
    /// Largest |quantised - float| over every tick and action dimension, env units, with both
    /// policies' deterministic actions on the quantised run's observations.
    pub action_diff_max: f64,
    /// Root mean square of the same differences.
    pub action_diff_rms: f64,
}

/// How a finished run ends: its exit code and, unless it is 0, why.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Verdict {
    /// The process exit code.
    pub code: ExitCode,
    /// One sentence for stderr.
    pub message: Option<String>,
}

impl Report {
    /// Mean native return over the episodes.
    pub fn mean_return(&self) -> f64 {
        mean(self.episodes.iter().map(|e| e.ret))
    }

    /// Exit code: the PIL or the board disagreeing with native is worse than a missed deadline.
    /// The deadline is judged on the board with `--hil`, else on the emulated MCU with `--pil`,
    /// on the host otherwise.
    pub fn verdict(&self) -> Verdict {
        let fail = |code, message: String| Verdict {
            code,
            message: Some(message),
        };
        let equal = |yes: bool| if yes { "equal" } else { "different" };
        if let Some(hil) = self
            .hil
            .as_ref()
            .filter(|h| h.action_mismatches > 0 || !h.returns_equal)
        {
            return fail(
                ExitCode::PilMismatch,
                format!(
                    "the board disagrees with the native controller: {} ticks with different actions, returns {}",
                    hil.action_mismatches,
                    equal(hil.returns_equal)
                ),
            );
        }
        if let Some(pil) = self
            .pil
            .as_ref()
            .filter(|p| p.action_mismatches > 0 || !p.returns_equal)
        {
            return fail(
                ExitCode::PilMismatch,
                format!(
                    "the emulated firmware disagrees with the native controller: {} ticks with different \
                     actions, returns {}",
                    pil.action_mismatches,
                    equal(pil.returns_equal)
                ),
            );
        }
        let missed = match (&self.hil, &self.pil) {
            (Some(hil), _) => (hil.missed_ticks > 0).then(|| {
                format!(
                    "missed the {:.0} us deadline on {} of {} ticks on the board at {} MHz (max {:.0} us)",
                    self.deadline_us, hil.missed_ticks, hil.board_us.count, hil.mcu_mhz, hil.board_us.max
                )
            }),
            (None, Some(pil)) => (pil.missed_ticks > 0).then(|| {
                format!(
                    "missed the {:.0} us deadline on {} of {} ticks at {} MHz (max {:.0} us)",
                    self.deadline_us, pil.missed_ticks, pil.implied_us.count, pil.mcu_mhz, pil.implied_us.max
                )
            }),
            (None, None) => (self.native.missed_ticks > 0).then(|| {
                format!(
                    "missed the {:.0} us deadline on {} of {} ticks on this host (max {:.1} us)",
                    self.deadline_us,
                    self.native.missed_ticks,
                    self.native.latency_us.count,
                    self.native.latency_us.max
                )
            }),
        };
        match missed {
            Some(message) => fail(ExitCode::DeadlineMissed, message),
            None => Verdict {
                code: ExitCode::Ok,
                message: None,
            },
        }
    }
}

fn mean(values: impl Iterator<Item = f64>) -> f64 {
    let (sum, n) = values.fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    if n == 0 { 0.0 } else { sum / n as f64 }
}

fn widths(w: &[usize]) -> String {
    w.iter()
        .map(ToString::to_string)
        .collect::<Vec<_>>()
        .join("-")
}

impl fmt::Display for Report {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let m = &self.model;
        let mode = match self.mode {
            Mode::Mean => "mean",
            Mode::Bounded => "bounded",
        };
        writeln!(
            f,
            "firmware-sim: {} ({} ticks of {:.1} ms), mode {mode}",
            self.task.id,
            self.task.max_episode_steps,
            self.task.dt_s * 1e3
        )?;
        write!(
            f,
            "model {} ({} bytes, {}): actor {}",
            m.path,
            m.bytes,
            m.task,
            widths(&m.actor_hidden)
        )?;
        if m.members > 0 {
            write!(
                f,
                ", ensemble {} x {}, N = {}, S = {}",
                m.members,
                widths(&m.ensemble_hidden),
                m.candidates,
                m.draws
            )?;
        }
        writeln!(f)?;
        writeln!(f)?;

        write!(
            f,
            "{:>7} {:>6} {:>6} {:>12}",
            "episode", "seed", "steps", "return"
        )?;
        if self.pil.is_some() {
            write!(f, " {:>13}", "pil return")?;
        }
        if self.hil.is_some() {
            write!(f, " {:>13}", "board return")?;
        }
        if self.float.is_some() {
            write!(f, " {:>13}", "float return")?;
        }
        writeln!(f)?;
        for (i, e) in self.episodes.iter().enumerate() {
            let end = if e.terminated { "T" } else { " " };
            write!(
                f,
                "{i:>7} {:>6} {:>5}{end} {:>12.2}",
                e.seed, e.steps, e.ret
            )?;
            if let Some(r) = e.pil_return {
                write!(f, " {r:>13.2}")?;
            }
            if let Some(r) = self.hil.as_ref().and_then(|h| h.returns.get(i)) {
                write!(f, " {r:>13.2}")?;
            }
            if let Some(r) = e.float_return {
                write!(f, " {r:>13.2}")?;
            }
            writeln!(f)?;
        }
        write!(
            f,
            "{:>7} {:>6} {:>6} {:>12.2}",
            "mean",
            "",
            "",
            self.mean_return()
        )?;
        if self.pil.is_some() {
            write!(
                f,
                " {:>13.2}",
                mean(self.episodes.iter().filter_map(|e| e.pil_return))
            )?;
        }
        if let Some(hil) = &self.hil {
            write!(f, " {:>13.2}", mean(hil.returns.iter().copied()))?;
        }
        if let Some(float) = &self.float {
            write!(f, " {:>13.2}", float.mean_return)?;
        }
        writeln!(f)?;
        if self.episodes.iter().any(|e| e.terminated) {
            writeln!(f, "(T: terminated before the time limit)")?;
        }
        writeln!(f)?;

        writeln!(
            f,
            "{:<26} {:>10} {:>10} {:>10} {:>10} {:>14}",
            "per tick", "p50", "p99", "max", "deadline", "missed"
        )?;
        let n = &self.native.latency_us;
        writeln!(
            f,
            "{:<26} {:>10.1} {:>10.1} {:>10.1} {:>10.0} {:>14}",
            "native, us (this host)",
            n.p50,
            n.p99,
            n.max,
            self.deadline_us,
            format!("{}/{}", self.native.missed_ticks, n.count)
        )?;
        if let Some(c) = &self.native.candidates {
            let spread: Vec<String> = c.ticks.iter().map(|[n, t]| format!("{n}: {t}")).collect();
            writeln!(
                f,
                "candidates scored under the deadline (of {}): min {}, median {}, max {}; N': ticks {}",
                c.of,
                c.min,
                c.p50,
                c.max,
                spread.join(", ")
            )?;
        }
        if let Some(p) = &self.pil {
            let i = &p.instructions;
            writeln!(
                f,
                "{:<26} {:>10.0} {:>10.0} {:>10.0}",
                "PIL, instructions", i.p50, i.p99, i.max
            )?;
            let t = &p.implied_us;
            writeln!(
                f,
                "{:<26} {:>10.1} {:>10.1} {:>10.1} {:>10.0} {:>14}",
                format!("PIL, us at {} MHz", p.mcu_mhz),
                t.p50,
                t.p99,
                t.max,
                self.deadline_us,
                format!("{}/{}", p.missed_ticks, t.count)
            )?;
            writeln!(
                f,
                "PIL vs native: {} ({} ticks with different actions)",
                if p.returns_equal && p.action_mismatches == 0 {
                    "identical"
                } else {
                    "DIFFERENT"
                },
                p.action_mismatches
            )?;
        }
        if let Some(h) = &self.hil {
            let c = &h.cycles;
            writeln!(
                f,
                "{:<26} {:>10.0} {:>10.0} {:>10.0}",
                "board, cycles", c.p50, c.p99, c.max
            )?;
            let t = &h.board_us;
            writeln!(
                f,
                "{:<26} {:>10.1} {:>10.1} {:>10.1} {:>10.0} {:>14}",
                format!("board, us at {} MHz", h.mcu_mhz),
                t.p50,
                t.p99,
                t.max,
                self.deadline_us,
                format!("{}/{}", h.missed_ticks, t.count)
            )?;
            let r = &h.round_trip_us;
            writeln!(
                f,
                "{:<26} {:>10.1} {:>10.1} {:>10.1} {:>10.0} {:>14}",
                format!("round trip, us ({} Bd)", h.baud),
                r.p50,
                r.p99,
                r.max,
                self.deadline_us,
                format!("({}/{})", h.round_trips_over_deadline, r.count)
            )?;
            writeln!(
                f,
                "board ({}) vs native: {} ({} ticks with different actions)",
                h.device,
                if h.returns_equal && h.action_mismatches == 0 {
                    "identical"
                } else {
                    "DIFFERENT"
                },
                h.action_mismatches
            )?;
        }
        if let Some(fl) = &self.float {
            writeln!(
                f,
                "quantised vs float action ({} ticks, env units): max |diff| {:.4}, RMS {:.4}",
                fl.ticks, fl.action_diff_max, fl.action_diff_rms
            )?;
        }
        Ok(())
    }
}
