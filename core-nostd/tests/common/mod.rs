//! Random networks and calibration data shared by the integration tests.
#![allow(dead_code)] // each test binary uses a different part

pub mod firmware;

use bex_core::Rng;
use bex_core::SelectionParams;
use bex_core::export::{FloatActor, FloatEnsemble, ModelSpec};

/// A random actor and ensemble with calibration observations of uneven per-dimension scales.
pub struct Fixture {
    pub obs_dim: usize,
    pub action_dim: usize,
    pub actor: FloatActor,
    pub ensemble: FloatEnsemble,
    pub obs_mean: Vec<f32>,
    pub obs_std: Vec<f32>,
    pub delta_mean: Vec<f32>,
    pub delta_std: Vec<f32>,
    pub action_scale: Vec<f32>,
    pub action_bias: Vec<f32>,
    pub selection: SelectionParams,
    /// K x D raw observations.
    pub calibration: Vec<f32>,
    /// Per-dimension centre and spread the observations were drawn with.
    pub centre: Vec<f32>,
    pub spread: Vec<f32>,
}

impl Fixture {
    pub fn new(
        seed: u64,
        obs_dim: usize,
        action_dim: usize,
        hidden: &[usize],
        members: usize,
        selection: SelectionParams,
    ) -> Self {
        let mut rng = Rng::new(seed);
        let actor = FloatActor::random(obs_dim, hidden, action_dim, &mut rng);
        let ensemble = FloatEnsemble::random(members, obs_dim, hidden, action_dim, &mut rng);
        let centre: Vec<f32> = (0..obs_dim).map(|_| 4.0 * rng.uniform() - 2.0).collect();
        let spread: Vec<f32> = (0..obs_dim).map(|_| 0.1 + 4.9 * rng.uniform()).collect();
        let k = 256;
        let mut calibration = Vec::with_capacity(k * obs_dim);
        for _ in 0..k {
            for d in 0..obs_dim {
                calibration.push(centre[d] + spread[d] * rng.normal());
            }
        }
        let mut fixture = Self {
            obs_dim,
            action_dim,
            actor,
            ensemble,
            obs_mean: vec![0.0; obs_dim],
            obs_std: vec![1.0; obs_dim],
            delta_mean: vec![0.0; obs_dim],
            delta_std: vec![1.0; obs_dim],
            action_scale: (0..action_dim).map(|i| 0.5 + i as f32).collect(),
            action_bias: (0..action_dim).map(|i| 0.1 * i as f32).collect(),
            selection,
            calibration,
            centre,
            spread,
        };
        fixture.obs_mean.clone_from(&fixture.centre);
        fixture.obs_std.clone_from(&fixture.spread);
        fixture
    }

    pub fn spec(&self) -> ModelSpec<'_> {
        ModelSpec {
            task: "Hopper-v5",
            obs_dim: self.obs_dim,
            action_dim: self.action_dim,
            actor: &self.actor,
            ensemble: Some(&self.ensemble),
            obs_mean: &self.obs_mean,
            obs_std: &self.obs_std,
            delta_mean: &self.delta_mean,
            delta_std: &self.delta_std,
            action_scale: &self.action_scale,
            action_bias: &self.action_bias,
            selection: self.selection,
            calibration: &self.calibration,
        }
    }

    pub fn bytes(&self) -> Vec<u8> {
        bex_core::export::build(&self.spec())
            .expect("random fixture builds")
            .bytes
    }

    /// A fresh observation from the calibration distribution.
    pub fn observation(&self, rng: &mut Rng) -> Vec<f32> {
        (0..self.obs_dim)
            .map(|d| self.centre[d] + self.spread[d] * rng.normal())
            .collect()
    }
}

/// The small default fixture: Hopper-sized (D = 11, A = 3), hidden 32 x 32, M = 5, N = 16.
pub fn hopper_like(seed: u64) -> Fixture {
    Fixture::new(
        seed,
        11,
        3,
        &[32, 32],
        5,
        SelectionParams {
            candidates: 16,
            ..SelectionParams::default()
        },
    )
}
