//! InvertedPendulum (`inverted_pendulum_v4.py`, `inverted_pendulum_v5.py`): keep a pole upright
//! on a cart. Terminates when the observation is not finite or the pole angle |qpos[1]| > 0.2.
//! v4 pays 1 on every step, v5 pays 0 on the terminating step and reports it as `reward_survive`.
use super::Data;
use super::family::{Family, Noise, Outcome, Transition, Version};

const RESET_NOISE_SCALE: f64 = 0.01;
const MAX_ANGLE: f64 = 0.2;

pub(crate) struct InvertedPendulum {
    version: Version,
}

impl InvertedPendulum {
    pub(crate) fn new(version: Version) -> Self {
        Self { version }
    }
}

fn terminated(obs: impl IntoIterator<Item = f64>, angle: f64) -> bool {
    !obs.into_iter().all(f64::is_finite) || angle.abs() > MAX_ANGLE
}

impl Family for InvertedPendulum {
    fn xml(&self) -> &'static str {
        "inverted_pendulum.xml"
    }
    fn frame_skip(&self) -> usize {
        2
    }
    fn obs_dim(&self) -> usize {
        4
    }
    fn reset_noise(&self) -> (Noise, Noise) {
        (
            Noise::Uniform(RESET_NOISE_SCALE),
            Noise::Uniform(RESET_NOISE_SCALE),
        )
    }
    fn position(&self, _data: &Data) -> [f64; 2] {
        [0.0, 0.0]
    }
    /// qpos (cart position, pole angle), then qvel.
    fn observe(&self, data: &Data, obs: &mut Vec<f64>) {
        obs.extend_from_slice(data.qpos());
        obs.extend_from_slice(data.qvel());
    }
    fn outcome(&self, step: &Transition) -> Outcome {
        let (qpos, qvel) = (step.data.qpos(), step.data.qvel());
        let terminated = terminated(qpos.iter().chain(qvel).copied(), qpos[1]);
        match self.version {
            Version::V4 => Outcome {
                reward: 1.0,
                terminated,
                info: Vec::new(),
            },
            Version::V5 => {
                let reward = f64::from(u8::from(!terminated));
                Outcome {
                    reward,
                    terminated,
                    info: vec![("reward_survive", reward)],
                }
            }
        }
    }
    /// Exact: the rule reads the observation only.
    fn terminated_from_obs(&self, obs: &[f32]) -> bool {
        terminated(obs.iter().map(|&o| f64::from(o)), f64::from(obs[1]))
    }
}
