//! The memory a run's config needs, estimated before anything is allocated, and the refusal of a
//! config that cannot fit this machine.
//!
//! Without it an absurd size (`--hidden 4,100000000000`, `--buffer-size 1e11`, a billion
//! members) reaches libtorch, which aborts the process or panics with a C++ trace, after the run
//! folder was made. The estimate is an order of magnitude, not an accounting: the replay buffer
//! (twice: a checkpoint serialises a copy), every network's parameters with their gradients and
//! Adam moments, and the minibatches' activations with a generous factor for the backward pass.
//! A config over the machine's memory is refused with both numbers. This module allocates
//! nothing and never changes what a run computes.
use std::fmt;

use crate::config::Config;

/// Bytes per stored value (every tensor of a run is f32).
const F32: f64 = 4.0;
/// Copies of each trained parameter: the value, its gradient and Adam's two moments.
const TRAINED_COPIES: f64 = 4.0;
/// Activations kept per layer of one forward and backward pass, relative to its output.
const ACTIVATION_FACTOR: f64 = 8.0;

/// Where a run's memory goes, in bytes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Estimate {
    /// The replay buffer, twice (the buffer and the copy a checkpoint serialises).
    pub replay: f64,
    /// Parameters, gradients and optimiser state of the actor, critics, targets and ensemble.
    pub networks: f64,
    /// Minibatches, candidates and the activations of their forward and backward passes.
    pub working: f64,
}

impl Estimate {
    /// The whole estimate.
    pub fn total(&self) -> f64 {
        self.replay + self.networks + self.working
    }
}

/// A config whose estimate exceeds the machine.
#[derive(Debug, thiserror::Error)]
#[error(
    "this run needs about {} of memory (replay buffer {}, networks {}, working memory {}); \
     this machine has {}: lower buffer_size, batch_size, hidden, members or model_hidden",
    Bytes(estimate.total()),
    Bytes(estimate.replay),
    Bytes(estimate.networks),
    Bytes(estimate.working),
    Bytes(*available as f64)
)]
pub struct BudgetError {
    pub estimate: Estimate,
    /// The memory the estimate was compared with, in bytes.
    pub available: u64,
}

/// Parameters of a fully connected net `input -> hidden.. -> output` (weights and biases).
fn mlp_params(input: usize, hidden: &[usize], output: usize) -> f64 {
    let mut widths = vec![input as f64];
    widths.extend(hidden.iter().map(|&w| w as f64));
    widths.push(output as f64);
    widths.windows(2).map(|w| w[0] * w[1] + w[1]).sum()
}

/// The sum of a net's layer widths (its activations per input row).
fn mlp_width(input: usize, hidden: &[usize], output: usize) -> f64 {
    (input + output) as f64 + hidden.iter().map(|&w| w as f64).sum::<f64>()
}

/// The memory `config` needs on a task with these dimensions.
pub fn estimate(config: &Config, obs_dim: usize, action_dim: usize) -> Estimate {
    let row = (2 * obs_dim + action_dim + 2) as f64 * F32;
    let capacity = config
        .buffer_size
        .min(usize::try_from(config.steps).unwrap_or(usize::MAX));
    let replay = 2.0 * capacity as f64 * row;

    let hidden = &config.hidden.0;
    let actor = mlp_params(obs_dim, hidden, 2 * action_dim);
    let critic = mlp_params(obs_dim + action_dim, hidden, 1);
    // Actor and two critics trained, two target critics as plain copies.
    let mut networks = (TRAINED_COPIES * (actor + 2.0 * critic) + 2.0 * critic) * F32;
    let batch = config.batch_size as f64;
    // Actor and critics (and targets) over a minibatch, and the actor over the candidates.
    let mut working = batch * row
        + ACTIVATION_FACTOR
            * F32
            * (batch
                * (2.0 * mlp_width(obs_dim, hidden, 2 * action_dim)
                    + 4.0 * mlp_width(obs_dim + action_dim, hidden, 1))
                + config.candidates as f64 * mlp_width(obs_dim, hidden, 2 * action_dim));

    if config.algo.uses_model() {
        let members = config.members as f64;
        let model_hidden = &config.model_hidden.0;
        let (input, output) = (obs_dim + action_dim, 2 * (obs_dim + 1));
        networks += TRAINED_COPIES * members * mlp_params(input, model_hidden, output) * F32;
        let width = mlp_width(input, model_hidden, output);
        let model_batch = config.model_batch_size as f64;
        // Each member's bootstrap minibatch; the candidates and MVE's H imagined steps of the
        // SAC minibatch through every member.
        working += members * model_batch * row
            + ACTIVATION_FACTOR
                * F32
                * members
                * width
                * (model_batch + config.candidates as f64 + batch * (config.horizon as f64 + 1.0));
    }
    Estimate {
        replay,
        networks,
        working,
    }
}

/// The memory this process may use: physical memory, or the cgroup's limit when lower.
pub fn machine_memory() -> Option<u64> {
    let meminfo = std::fs::read_to_string("/proc/meminfo").ok()?;
    let total = meminfo
        .lines()
        .find_map(|l| l.strip_prefix("MemTotal:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())?
        .saturating_mul(1024);
    let limit = std::fs::read_to_string("/sys/fs/cgroup/memory.max")
        .ok()
        .and_then(|v| v.trim().parse::<u64>().ok());
    Some(limit.map_or(total, |l| l.min(total)))
}

/// Refuses `config` when its estimate exceeds `available` bytes.
pub fn check_against(
    config: &Config,
    obs_dim: usize,
    action_dim: usize,
    available: u64,
) -> Result<Estimate, BudgetError> {
    let estimate = estimate(config, obs_dim, action_dim);
    // A NaN estimate (it cannot be, but) is refused too.
    let fits = estimate.total() <= available as f64;
    if !fits {
        return Err(BudgetError {
            estimate,
            available,
        });
    }
    Ok(estimate)
}

/// Refuses `config` when its estimate exceeds this machine's memory (unknown memory: no check).
pub fn check(config: &Config, obs_dim: usize, action_dim: usize) -> Result<(), BudgetError> {
    match machine_memory() {
        Some(available) => check_against(config, obs_dim, action_dim, available).map(|_| ()),
        None => Ok(()),
    }
}

/// Bytes in binary units, three significant digits.
struct Bytes(f64);

impl fmt::Display for Bytes {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        const UNITS: [&str; 7] = ["B", "KiB", "MiB", "GiB", "TiB", "PiB", "EiB"];
        let (mut value, mut unit) = (self.0, 0);
        while value >= 1024.0 && unit + 1 < UNITS.len() {
            value /= 1024.0;
            unit += 1;
        }
        if unit == 0 {
            write!(f, "{value:.0} B")
        } else {
            write!(f, "{value:.3} {} ({:.3e} bytes)", UNITS[unit], self.0)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{Algo, Layers};

    const GIB: u64 = 1 << 30;

    #[test]
    fn the_default_config_fits_a_small_machine() {
        // HalfCheetah (17 observations, 6 actions), SB3's defaults: about 340 MB of replay.
        let config = Config::default();
        let estimate = check_against(&config, 17, 6, 2 * GIB).unwrap();
        assert!(
            estimate.replay > 3.0e8 && estimate.replay < 4.0e8,
            "{estimate:?}"
        );
        let paper = Config {
            algo: Algo::SacMveBe,
            ..Config::with_preset(Some(crate::config::Preset::Paper))
        };
        check_against(&paper, 17, 6, 2 * GIB).unwrap();
    }

    #[test]
    fn absurd_sizes_are_refused_with_the_numbers() {
        let absurd = [
            Config {
                hidden: Layers(vec![4, 100_000_000_000]),
                ..Config::default()
            },
            Config {
                batch_size: 100_000_000_000,
                buffer_size: 100_000_000_000,
                ..Config::default()
            },
            Config {
                algo: Algo::SacBe,
                members: 1_000_000_000,
                ..Config::default()
            },
            Config {
                steps: 100_000_000_000,
                buffer_size: 100_000_000_000,
                ..Config::default()
            },
            Config {
                hidden: Layers(vec![usize::MAX, usize::MAX]),
                ..Config::default()
            },
        ];
        for config in absurd {
            let err = check_against(&config, 4, 1, 128 * GIB).unwrap_err();
            let message = err.to_string();
            assert!(
                message.contains("this machine has 128.000 GiB"),
                "{message}"
            );
            assert!(err.estimate.total() > (128 * GIB) as f64, "{message}");
        }
    }

    #[test]
    fn this_machine_reports_its_memory() {
        assert!(machine_memory().is_some_and(|m| m > 0));
    }
}
