//! HalfCheetah (`half_cheetah_v4.py`, `half_cheetah_v5.py`): run forward; never terminates.
//! v4 and v5 are numerically identical; only v5's info key `reward_forward` (v4: `reward_run`)
//! differs.
use super::Data;
use super::family::{Family, Noise, Outcome, Transition, Version, control_cost};

const FORWARD_REWARD_WEIGHT: f64 = 1.0;
const CTRL_COST_WEIGHT: f64 = 0.1;
const RESET_NOISE_SCALE: f64 = 0.1;

pub(crate) struct HalfCheetah {
    version: Version,
}

impl HalfCheetah {
    pub(crate) fn new(version: Version) -> Self {
        Self { version }
    }
}

impl Family for HalfCheetah {
    fn xml(&self) -> &'static str {
        "half_cheetah.xml"
    }
    fn frame_skip(&self) -> usize {
        5
    }
    fn obs_dim(&self) -> usize {
        17
    }
    fn reset_noise(&self) -> (Noise, Noise) {
        (
            Noise::Uniform(RESET_NOISE_SCALE),
            Noise::Normal(RESET_NOISE_SCALE),
        )
    }
    fn position(&self, data: &Data) -> [f64; 2] {
        [data.qpos()[0], 0.0]
    }
    /// qpos without the x position, then qvel.
    fn observe(&self, data: &Data, obs: &mut Vec<f64>) {
        obs.extend_from_slice(&data.qpos()[1..]);
        obs.extend_from_slice(data.qvel());
    }
    fn outcome(&self, step: &Transition) -> Outcome {
        let x_position = step.data.qpos()[0];
        let x_velocity = (x_position - step.before[0]) / step.dt;
        let ctrl_cost = control_cost(CTRL_COST_WEIGHT, step.action);
        let forward_reward = FORWARD_REWARD_WEIGHT * x_velocity;
        let reward = forward_reward - f64::from(ctrl_cost);
        let forward_key = match self.version {
            Version::V4 => "reward_run",
            Version::V5 => "reward_forward",
        };
        let info = vec![
            ("x_position", x_position),
            ("x_velocity", x_velocity),
            (forward_key, forward_reward),
            ("reward_ctrl", f64::from(-ctrl_cost)),
        ];
        Outcome {
            reward,
            terminated: false,
            info,
        }
    }
    fn terminated_from_obs(&self, _obs: &[f32]) -> bool {
        false
    }
}
