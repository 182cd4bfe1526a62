//! Hopper (`hopper_v4.py`, `hopper_v5.py`): hop forward without falling.
//!
//! Terminates when unhealthy: z = qpos[1] not in (0.7, inf), angle = qpos[2] not in (-0.2, 0.2),
//! or any of qpos[2:], qvel not in (-100, 100) (all strict). v4 pays the healthy reward on the
//! terminating step too (`float(is_healthy or terminate_when_unhealthy)`), v5 does not; v5 adds
//! the reward breakdown to info.
use super::Data;
use super::family::{Family, Noise, Outcome, Transition, Version, clip, planar_walker_outcome};

const HEALTHY_STATE: (f64, f64) = (-100.0, 100.0);
const HEALTHY_Z: (f64, f64) = (0.7, f64::INFINITY);
const HEALTHY_ANGLE: (f64, f64) = (-0.2, 0.2);
const RESET_NOISE_SCALE: f64 = 5e-3;
/// Gymnasium clips the observed velocities to this.
const VELOCITY_CLIP: f64 = 10.0;

pub(crate) struct Hopper {
    version: Version,
}

impl Hopper {
    pub(crate) fn new(version: Version) -> Self {
        Self { version }
    }
}

fn inside((low, high): (f64, f64), x: f64) -> bool {
    low < x && x < high
}

fn is_healthy(qpos: &[f64], qvel: &[f64]) -> bool {
    let state_ok = qpos[2..]
        .iter()
        .chain(qvel)
        .all(|&s| inside(HEALTHY_STATE, s));
    state_ok && inside(HEALTHY_Z, qpos[1]) && inside(HEALTHY_ANGLE, qpos[2])
}

impl Family for Hopper {
    fn xml(&self) -> &'static str {
        "hopper.xml"
    }
    fn frame_skip(&self) -> usize {
        4
    }
    fn obs_dim(&self) -> usize {
        11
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
            is_healthy(step.data.qpos(), step.data.qvel()),
        )
    }
    /// The observation holds z, the angle and qpos[2:], but its velocities are clipped to ±10, so
    /// the rule's |qvel| < 100 bound can never fire here: only a state that breaks that bound
    /// alone (and no other) is judged healthy by mistake.
    fn terminated_from_obs(&self, obs: &[f32]) -> bool {
        let (z, angle) = (f64::from(obs[0]), f64::from(obs[1]));
        let state_ok = obs[1..]
            .iter()
            .all(|&s| inside(HEALTHY_STATE, f64::from(s)));
        !(state_ok && inside(HEALTHY_Z, z) && inside(HEALTHY_ANGLE, angle))
    }
}
