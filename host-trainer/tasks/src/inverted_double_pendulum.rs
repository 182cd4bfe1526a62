//! InvertedDoublePendulum (`inverted_double_pendulum_v4.py`, `..._v5.py`): balance two stacked
//! poles on a cart. Terminates when the tip (site 0) is at height y <= 1.
//!
//! The tip position is `site_xpos`, which MuJoCo last computed inside the final substep, so it
//! lags qpos by one substep; Gymnasium reads it that way and so do we. v4 pays the alive bonus 10
//! on every step and observes all three constraint forces (11 values); v5 pays 0 on the
//! terminating step, observes only the first constraint force (9 values) and reports the
//! reward terms in info.
use super::Data;
use super::family::{Family, Noise, Outcome, Transition, Version, clip};

const ALIVE_BONUS: f64 = 10.0;
const RESET_NOISE_SCALE: f64 = 0.1;
/// Gymnasium clips observed velocities and constraint forces to this.
const CLIP: f64 = 10.0;
/// The episode ends when the tip is at or below this height.
const MIN_TIP_HEIGHT: f64 = 1.0;
/// Heights of the second hinge above the first and of the tip above the second
/// (`inverted_double_pendulum.xml`: body `pole2` at z 0.6, site `tip` at z 0.6).
const POLE_LENGTHS: [f64; 2] = [0.6, 0.6];

pub(crate) struct InvertedDoublePendulum {
    version: Version,
}

impl InvertedDoublePendulum {
    pub(crate) fn new(version: Version) -> Self {
        Self { version }
    }

    fn observed_constraint_forces(&self) -> usize {
        match self.version {
            Version::V4 => 3,
            Version::V5 => 1,
        }
    }
}

impl Family for InvertedDoublePendulum {
    fn xml(&self) -> &'static str {
        "inverted_double_pendulum.xml"
    }
    fn frame_skip(&self) -> usize {
        5
    }
    fn obs_dim(&self) -> usize {
        8 + self.observed_constraint_forces()
    }
    fn reset_noise(&self) -> (Noise, Noise) {
        (
            Noise::Uniform(RESET_NOISE_SCALE),
            Noise::Normal(RESET_NOISE_SCALE),
        )
    }
    fn position(&self, _data: &Data) -> [f64; 2] {
        [0.0, 0.0]
    }
    /// Cart position, sin and cos of both hinge angles, qvel clipped to ±10, and the constraint
    /// forces (v4 all three, v5 the first) clipped to ±10.
    fn observe(&self, data: &Data, obs: &mut Vec<f64>) {
        let qpos = data.qpos();
        obs.push(qpos[0]);
        obs.extend(qpos[1..].iter().map(|q| q.sin()));
        obs.extend(qpos[1..].iter().map(|q| q.cos()));
        obs.extend(data.qvel().iter().map(|&v| clip(v, CLIP)));
        let forces = &data.qfrc_constraint()[..self.observed_constraint_forces()];
        obs.extend(forces.iter().map(|&f| clip(f, CLIP)));
    }
    fn outcome(&self, step: &Transition) -> Outcome {
        let [x, _, y] = step.data.site_xpos()[0];
        let qvel = step.data.qvel();
        let (v1, v2) = (qvel[1], qvel[2]);
        let distance_penalty = 0.01 * (x * x) + (y - 2.0) * (y - 2.0);
        let velocity_penalty = 1e-3 * (v1 * v1) + 5e-3 * (v2 * v2);
        let terminated = y <= MIN_TIP_HEIGHT;
        match self.version {
            Version::V4 => {
                let reward = ALIVE_BONUS - distance_penalty - velocity_penalty;
                Outcome {
                    reward,
                    terminated,
                    info: Vec::new(),
                }
            }
            Version::V5 => {
                let alive_bonus = ALIVE_BONUS * f64::from(u8::from(!terminated));
                let reward = alive_bonus - distance_penalty - velocity_penalty;
                let info = vec![
                    ("reward_survive", alive_bonus),
                    ("distance_penalty", -distance_penalty),
                    ("velocity_penalty", -velocity_penalty),
                ];
                Outcome {
                    reward,
                    terminated,
                    info,
                }
            }
        }
    }
    /// Recomputes the tip height from the observed angles: 0.6 cos(q1) + 0.6 cos(q1 + q2). The
    /// true rule reads the tip position from one substep (0.01 s) earlier, so near the threshold
    /// the two can disagree by one step.
    fn terminated_from_obs(&self, obs: &[f32]) -> bool {
        let [sin1, sin2, cos1, cos2] = [obs[1], obs[2], obs[3], obs[4]].map(f64::from);
        let cos12 = cos1 * cos2 - sin1 * sin2;
        let y = POLE_LENGTHS[0] * cos1 + POLE_LENGTHS[1] * cos12;
        y <= MIN_TIP_HEIGHT
    }
}
