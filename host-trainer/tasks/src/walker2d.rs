//! Walker2d (`walker2d_v4.py`, `walker2d_v5.py`): walk forward without falling.
//!
//! Terminates when unhealthy: z = qpos[1] not in (0.8, 2.0) or angle = qpos[2] not in (-1, 1)
//! (strict). v4 pays the healthy reward on the terminating step too, v5 does not; v5 loads its
//! own model (`walker2d_v5.xml`: the left foot's friction is 1.9, not 0.9) and adds the reward
//! breakdown to info.
use super::Data;
use super::family::{Family, Noise, Outcome, Transition, Version, clip, planar_walker_outcome};

const HEALTHY_Z: (f64, f64) = (0.8, 2.0);
const HEALTHY_ANGLE: (f64, f64) = (-1.0, 1.0);
const RESET_NOISE_SCALE: f64 = 5e-3;
/// Gymnasium clips the observed velocities to this.
const VELOCITY_CLIP: f64 = 10.0;

pub(crate) struct Walker2d {
    version: Version,
}

impl Walker2d {
    pub(crate) fn new(version: Version) -> Self {
        Self { version }
    }
}

fn is_healthy(z: f64, angle: f64) -> bool {
    let inside = |(low, high): (f64, f64), x: f64| low < x && x < high;
    inside(HEALTHY_Z, z) && inside(HEALTHY_ANGLE, angle)
}

impl Family for Walker2d {
    fn xml(&self) -> &'static str {
        match self.version {
            Version::V4 => "walker2d.xml",
            Version::V5 => "walker2d_v5.xml",
        }
    }
    fn frame_skip(&self) -> usize {
        4
    }
    fn obs_dim(&self) -> usize {
        17
    }
    fn reset_noise(&self) -> (Noise, Noise) {
        (
            Noise::Uniform(RESET_NOISE_SCALE),
            Noise::Uniform(RESET_NOISE_SCALE),
        )
    }
    fn position(&self, data: &Data) -> [f64; 2] {
        [data.qpos()[0], 0.0]
    }
    /// qpos without the x position, then qvel clipped to ±10.
    fn observe(&self, data: &Data, obs: &mut Vec<f64>) {
        obs.extend_from_slice(&data.qpos()[1..]);
        obs.extend(data.qvel().iter().map(|&v| clip(v, VELOCITY_CLIP)));
    }
    fn outcome(&self, step: &Transition) -> Outcome {
        planar_walker_outcome(
            self.version,
            step,
            is_healthy(step.data.qpos()[1], step.data.qpos()[2]),
        )
    }
    /// Exact: the observation starts with z and the angle.
    fn terminated_from_obs(&self, obs: &[f32]) -> bool {
        !is_healthy(f64::from(obs[0]), f64::from(obs[1]))
    }
}
