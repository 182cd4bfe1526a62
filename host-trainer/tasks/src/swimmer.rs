//! Swimmer (`swimmer_v4.py`, `swimmer_v5.py`): swim forward in viscous fluid; never terminates.
//! v4 and v5 are numerically identical; their info keys differ.
use super::Data;
use super::family::{Family, Noise, Outcome, Transition, Version, control_cost, norm};

const FORWARD_REWARD_WEIGHT: f64 = 1.0;
const CTRL_COST_WEIGHT: f64 = 1e-4;
const RESET_NOISE_SCALE: f64 = 0.1;

pub(crate) struct Swimmer {
    version: Version,
}

impl Swimmer {
    pub(crate) fn new(version: Version) -> Self {
        Self { version }
    }
}

impl Family for Swimmer {
    fn xml(&self) -> &'static str {
        "swimmer.xml"
    }
    fn frame_skip(&self) -> usize {
        4
    }
    fn obs_dim(&self) -> usize {
        8
    }
    fn reset_noise(&self) -> (Noise, Noise) {
        (
            Noise::Uniform(RESET_NOISE_SCALE),
            Noise::Uniform(RESET_NOISE_SCALE),
        )
    }
    fn position(&self, data: &Data) -> [f64; 2] {
        [data.qpos()[0], data.qpos()[1]]
    }
    /// qpos without the x and y position, then qvel.
    fn observe(&self, data: &Data, obs: &mut Vec<f64>) {
        obs.extend_from_slice(&data.qpos()[2..]);
        obs.extend_from_slice(data.qvel());
    }
    fn outcome(&self, step: &Transition) -> Outcome {
        let xy = self.position(step.data);
        let x_velocity = (xy[0] - step.before[0]) / step.dt;
        let y_velocity = (xy[1] - step.before[1]) / step.dt;
        let forward_reward = FORWARD_REWARD_WEIGHT * x_velocity;
        let ctrl_cost = control_cost(CTRL_COST_WEIGHT, step.action);
        let reward = forward_reward - f64::from(ctrl_cost);
        let info = match self.version {
            Version::V4 => vec![
                ("reward_fwd", forward_reward),
                ("reward_ctrl", f64::from(-ctrl_cost)),
                ("x_position", xy[0]),
                ("y_position", xy[1]),
                ("distance_from_origin", norm(xy)),
                ("x_velocity", x_velocity),
                ("y_velocity", y_velocity),
                ("forward_reward", forward_reward),
            ],
            Version::V5 => vec![
                ("x_position", xy[0]),
                ("y_position", xy[1]),
                ("distance_from_origin", norm(xy)),
                ("x_velocity", x_velocity),
                ("y_velocity", y_velocity),
                ("reward_forward", forward_reward),
                ("reward_ctrl", f64::from(-ctrl_cost)),
            ],
        };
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
