//! The differential test of bex's SAC update against Stable-Baselines3's own `SAC.train`.
//!
//! The fixture (`tests/fixtures/sb3/sac-hopper.npz`, re-recorded by
//! `scripts/record-sb3-fixture.sh`) holds SB3 2.9's SAC on Hopper-v4 with a [32, 32] net: its
//! initial weights, 3000 warm-up transitions from its replay buffer (terminal ones included), the
//! batch indices and the standard normal noise of 10 consecutive updates, and after every update
//! SB3's losses, every parameter and every Adam moment. The noise is the stream bex's
//! `Sac::update` draws from `nn::rng(seed, stream::TRAIN)`, fed to SB3 through a patched
//! `Normal.rsample`, so both sides take the same batches and the same draws and the test runs the
//! production update unchanged.
//!
//! Both sides compute in f32 with the same libtorch version, but not with the same kernels: bex
//! fuses the actor's two heads into one matmul, evaluates the twin critics with one `baddbmm`,
//! writes the Gaussian's log-density from the noise (-eps^2 / 2 - log sigma) where torch's `Normal`
//! recomputes it from the sample, folds Adam's step into one `addcdiv_` and keeps log alpha and
//! its Adam in f64, so the values agree to rounding, not bit for bit. The bound is [`RELATIVE`] of
//! each tensor's norm at every update (Adam's second moments, quadratic in the gradients: twice
//! it). Measured over the 10 updates: losses within 9e-7, every parameter within 2e-7, the
//! critics' Adam moments within 7e-7, the actor's within 7e-6 (first) and 1.3e-5 (second): the
//! actor's gradient is a difference of the entropy and Q terms, so its rounding shows most.
//! `cargo test -p host-trainer --test sb3_update -- --nocapture` prints the table
//! (`BEX_SB3_DETAIL=1`: every quantity).
//!
//! The one term that does not agree is the squash correction's epsilon: bex computes
//! `log((1 + 1e-6) - a^2)` in f32, where `1 + 1e-6` rounds to `1 + 8 ulp = 1 + 9.54e-7`, SB3
//! `log(1 - a^2 + 1e-6)`. The two agree to rounding while 1 - a^2 is far above 1e-6 and part by
//! ln(1e-6 / 9.54e-7) = 0.047 nats per action dimension whose tanh rounds to +-1;
//! [`the_squash_epsilon_is_the_one_term_that_differs`] measures it, and shows that SB3's formula
//! closes the gap.
use std::collections::HashMap;
use std::path::Path;

use bex::config::{Config, Layers};
use bex::nn;
use bex::replay::ReplayBuffer;
use bex::sac::{self, Sac};
use bex::train::stream;
use tch::{Device, Kind, Tensor};

/// The largest ||bex - SB3|| / ||SB3|| any parameter, first moment or loss may reach at any
/// update (Adam's second moments: twice this, see [`bound`]).
const RELATIVE: f64 = 1e-5;

const OBS: usize = 11;
const ACTIONS: usize = 3;

struct Fixture(HashMap<String, Tensor>);

impl Fixture {
    fn load() -> Self {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/sb3/sac-hopper.npz");
        let tensors = Tensor::read_npz(&path).unwrap_or_else(|e| {
            panic!(
                "{}: {e} (re-record with scripts/record-sb3-fixture.sh)",
                path.display()
            )
        });
        Self(tensors.into_iter().collect())
    }

    fn get(&self, name: &str) -> &Tensor {
        self.0
            .get(name)
            .unwrap_or_else(|| panic!("the fixture has no array `{name}`"))
    }

    fn at(&self, name: &str, update: usize) -> &Tensor {
        self.get(&format!("{name}_{update}"))
    }

    fn meta(&self) -> Meta {
        let m = nn::to_vec(&self.get("meta").to_kind(Kind::Float));
        let [seed, collect, updates, batch, h0, h1] = m.as_slice() else {
            panic!("the fixture's meta is {m:?}, expected 6 numbers");
        };
        Meta {
            seed: *seed as u64,
            collect: *collect as usize,
            updates: *updates as usize,
            batch: *batch as usize,
            hidden: vec![*h0 as usize, *h1 as usize],
        }
    }
}

struct Meta {
    seed: u64,
    collect: usize,
    updates: usize,
    batch: usize,
    hidden: Vec<usize>,
}

/// ||a - b|| / ||b|| (0 when both are zero; the difference's norm when only `b` is).
fn relative(a: &Tensor, b: &Tensor) -> f64 {
    let (a, b) = (a.to_kind(Kind::Double), b.to_kind(Kind::Double).view_as(a));
    let diff = (&a - &b).norm().double_value(&[]);
    let scale = b.norm().double_value(&[]);
    if scale == 0.0 { diff } else { diff / scale }
}

fn relative_scalar(a: f64, b: f64) -> f64 {
    if b == 0.0 {
        a.abs()
    } else {
        (a - b).abs() / b.abs()
    }
}

/// The fixture's SAC: SB3's defaults (bex's too) with its net and batch.
fn fixture_config(meta: &Meta) -> Config {
    Config {
        task: "Hopper-v4".into(),
        hidden: Layers(meta.hidden.clone()),
        batch_size: meta.batch,
        ..Config::default()
    }
}

/// bex's agent with SB3's initial weights and a replay buffer holding SB3's transitions.
fn bex_from(fixture: &Fixture, meta: &Meta, config: &Config) -> (Sac, ReplayBuffer) {
    let mut agent = Sac::new(
        OBS,
        ACTIONS,
        config,
        &mut nn::rng(meta.seed, stream::INIT),
        Device::Cpu,
    );
    // bex's checkpoint names, each with its value before the first update.
    let initial = |name: &str| Some(fixture.at(name, 0).shallow_clone());
    agent
        .load(&initial, (0, 0))
        .expect("the fixture's initial weights fit bex's layout");
    agent.temperature.log_alpha = fixture.at("log_alpha", 0).double_value(&[0]);

    let mut buffer = ReplayBuffer::new(meta.collect, OBS, ACTIONS, Device::Cpu);
    let rows = |name: &str| nn::to_vec(fixture.get(name));
    let (obs, actions, rewards, next_obs, terminated) = (
        rows("obs"),
        rows("actions"),
        rows("rewards"),
        rows("next_obs"),
        rows("terminated"),
    );
    for i in 0..meta.collect {
        buffer.push(
            &obs[i * OBS..(i + 1) * OBS],
            &actions[i * ACTIONS..(i + 1) * ACTIONS],
            rewards[i],
            terminated[i] == 1.0,
            &next_obs[i * OBS..(i + 1) * OBS],
        );
    }
    (agent, buffer)
}

#[test]
fn the_fixture_noise_is_the_stream_bex_draws() {
    // If rand or rand_distr changed how they draw, the fixture no longer holds bex's noise: every
    // other comparison would then fail for a reason that is not the update.
    let fixture = Fixture::load();
    let meta = fixture.meta();
    let recorded = fixture.get("noise");
    let mut rng = nn::rng(meta.seed, stream::TRAIN);
    for draw in 0..2 * meta.updates {
        let ours = nn::normal(&mut rng, meta.batch, ACTIONS, Device::Cpu);
        assert!(
            ours.equal(&recorded.get(draw as i64)),
            "draw {draw}: the fixture's noise is not bex's Rng stream (re-record with \
             scripts/record-sb3-fixture.sh)"
        );
    }
}

#[test]
fn the_warm_up_holds_terminal_transitions() {
    let fixture = Fixture::load();
    let terminated = nn::to_vec(fixture.get("terminated"));
    let ends = terminated.iter().filter(|t| **t == 1.0).count();
    assert!(
        ends >= 10 && terminated.iter().all(|t| *t == 0.0 || *t == 1.0),
        "{ends} terminal transitions"
    );
    // The batches draw some of them, so the (1 - done) cut is exercised.
    let indices = Vec::<i64>::try_from(&fixture.get("indices").view(-1)).unwrap();
    let drawn = indices
        .iter()
        .filter(|i| terminated[**i as usize] == 1.0)
        .count();
    assert!(drawn >= 10, "the batches draw {drawn} terminal transitions");
}

/// Runs the fixture's updates through bex's `Sac::update` with `config` (the fixture's own, or a
/// deliberately wrong one) and returns, per update, every compared quantity's relative error.
fn replay_updates(fixture: &Fixture, config: &Config) -> Vec<Vec<(String, f64)>> {
    let meta = fixture.meta();
    let (mut agent, buffer) = bex_from(fixture, &meta, config);
    let mut rng = nn::rng(meta.seed, stream::TRAIN);
    let losses = fixture.get("losses");
    let scalar = |name: &str, k: usize| fixture.at(name, k).double_value(&[0]);
    (1..=meta.updates)
        .map(|k| {
            let index = fixture.get("indices").get(k as i64 - 1);
            let batch = buffer.split(&buffer.rows().index_select(0, &index));
            let ours = agent.update(&batch, &mut rng);
            let sb3 = |column: i64| losses.double_value(&[k as i64 - 1, column]);
            let t = &agent.temperature;
            let mut errors: Vec<(String, f64)> = [
                ("critic loss", ours.critic, sb3(0)),
                ("actor loss", ours.actor, sb3(1)),
                ("alpha used", ours.alpha, sb3(2)),
                ("alpha loss", ours.alpha_loss, sb3(3)),
                ("log_alpha", t.log_alpha, scalar("log_alpha", k)),
                ("log_alpha_adam_m", t.adam.m, scalar("log_alpha_adam_m", k)),
                ("log_alpha_adam_v", t.adam.v, scalar("log_alpha_adam_v", k)),
            ]
            .into_iter()
            .map(|(name, a, b)| (name.to_string(), relative_scalar(a, b)))
            .collect();
            for (name, tensor) in agent.tensors() {
                let error = relative(&tensor, fixture.at(&name, k));
                errors.push((name, error));
            }
            let steps = agent.adam_steps();
            assert_eq!(
                (steps.0, steps.1, agent.temperature.adam.step),
                (k as i64, k as i64, k as i64),
                "Adam step counts after update {k}"
            );
            errors
        })
        .collect()
}

/// The bound on one quantity: [`RELATIVE`], twice it for Adam's second moments (quadratic in the
/// gradients, so their relative error is twice the gradients').
fn bound(name: &str) -> f64 {
    if name.ends_with("adam_v") {
        2.0 * RELATIVE
    } else {
        RELATIVE
    }
}

/// "update k: name differs by e" for every quantity past its bound.
fn failures(errors: &[Vec<(String, f64)>]) -> Vec<String> {
    errors
        .iter()
        .enumerate()
        .flat_map(|(k, row)| {
            row.iter()
                .filter(|(name, e)| e.is_nan() || *e > bound(name))
                .map(move |(name, e)| format!("update {}: {name} differs by {e:.2e}", k + 1))
        })
        .collect()
}

#[test]
fn every_update_agrees_with_sb3() {
    let fixture = Fixture::load();
    let errors = replay_updates(&fixture, &fixture_config(&fixture.meta()));
    println!("update  critic loss  actor loss  alpha loss  largest relative error");
    for (k, row) in errors.iter().enumerate() {
        let (name, error) = row
            .iter()
            .fold(("", 0.0), |a, (n, e)| if *e > a.1 { (n, *e) } else { a });
        println!(
            "{:>6}  {:>11.2e}  {:>10.2e}  {:>10.2e}  {name} {error:.2e}",
            k + 1,
            row[0].1,
            row[1].1,
            row[3].1
        );
        if std::env::var_os("BEX_SB3_DETAIL").is_some() {
            let listed: Vec<String> = row.iter().map(|(n, e)| format!("{n} {e:.1e}")).collect();
            println!("        {}", listed.join(", "));
        }
    }
    let failed = failures(&errors);
    assert!(
        failed.is_empty(),
        "bex's update left SB3's by more than {RELATIVE:e} (Adam's v: twice that):\n{}",
        failed.join("\n")
    );
    // The updates moved every network far beyond the tolerance, so agreement is not the absence
    // of change.
    let meta = fixture.meta();
    for name in ["actor", "critic", "critic_target"] {
        let moved = relative(fixture.at(name, meta.updates), fixture.at(name, 0));
        assert!(moved > 50.0 * RELATIVE, "{name} moved only {moved:.2e}");
    }
}

#[test]
fn the_comparison_sees_small_slips_in_the_equations() {
    // A test that cannot fail is no test: each of these slips (gamma and the learning rate off by
    // 0.1 %, tau by 10 %: the targets move by only 6e-4 of their norm in 10 updates) must push
    // the quantity it acts on past the bound.
    let fixture = Fixture::load();
    let right = fixture_config(&fixture.meta());
    let cases: [(&str, Config, &str); 3] = [
        (
            "gamma",
            Config {
                gamma: right.gamma * 1.001,
                ..right.clone()
            },
            "critic loss",
        ),
        (
            "tau",
            Config {
                tau: right.tau * 1.1,
                ..right.clone()
            },
            "critic_target",
        ),
        (
            "learning_rate",
            Config {
                learning_rate: right.learning_rate * 1.001,
                ..right.clone()
            },
            "actor",
        ),
    ];
    for (key, config, expected) in cases {
        let failed = failures(&replay_updates(&fixture, &config));
        assert!(
            failed.iter().any(|f| f.contains(&format!(": {expected} "))),
            "{key} slightly off went unseen in `{expected}` ({failed:?})"
        );
    }
}

#[test]
fn the_squash_epsilon_is_the_one_term_that_differs() {
    let fixture = Fixture::load();
    let (mu, log_std, eps) = (
        fixture.get("squash_mu"),
        fixture.get("squash_log_std"),
        fixture.get("squash_eps"),
    );
    let sb3 = nn::to_vec(fixture.get("squash_log_prob"));
    let (action, ours) = sac::squash(mu, log_std, eps);
    let ours = nn::to_vec(&ours);
    assert!(relative(&action, fixture.get("squash_action")) < 1e-6);
    // SB3's correction in f32, in its order: 1 - a^2, then + 1e-6.
    let gaussian = (eps.square() * -0.5 - log_std - 0.5 * (2.0 * std::f64::consts::PI).ln())
        .sum_dim_intlist(-1, true, Kind::Float);
    let sb3_formula = gaussian
        - (action.square().neg() + 1.0 + 1e-6)
            .log()
            .sum_dim_intlist(-1, true, Kind::Float);
    let sb3_formula = nn::to_vec(&sb3_formula);
    let pre_tanh =
        nn::to_vec(&(mu.narrow(1, 0, 1) + log_std.narrow(1, 0, 1).exp() * eps.narrow(1, 0, 1)));
    let saturating = nn::to_vec(&action.narrow(1, 0, 1));
    let saturated_gap = (1e-6f64 / ((1.0f32 + 1e-6) - 1.0) as f64).ln();
    for i in 0..sb3.len() {
        let u = pre_tanh[i].abs();
        let (gap, formula_gap) = ((ours[i] - sb3[i]) as f64, (sb3_formula[i] - sb3[i]) as f64);
        // With SB3's formula the log-density agrees everywhere, saturated or not.
        assert!(
            formula_gap.abs() < 1e-4,
            "u = {u}: SB3's formula is {formula_gap} off"
        );
        if u <= 4.0 {
            assert!(gap.abs() < 1e-3, "u = {u}: bex is {gap} nats off SB3");
        } else if saturating[i].abs() == 1.0 {
            // tanh(u) rounded to 1 in f32: 1 - a^2 = 0, and the gap is the two epsilons' ratio.
            assert!(
                (gap - saturated_gap).abs() < 1e-4,
                "u = {u}: bex is {gap} nats above SB3, expected {saturated_gap}"
            );
        }
    }
    assert!((saturated_gap - 0.0474).abs() < 1e-4, "{saturated_gap}");
    let saturated = saturating.iter().filter(|a| a.abs() == 1.0).count();
    assert!(saturated >= 10, "only {saturated} draws saturate");
}
