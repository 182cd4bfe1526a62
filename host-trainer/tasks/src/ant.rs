//! Ant (`ant_v4.py`, `ant_v5.py`): walk forward on four legs without flipping or jumping.
//!
//! Terminates when unhealthy: any of qpos, qvel not finite, or torso height qpos[2] outside
//! [0.2, 1.0] (inclusive). The velocities come from the torso's `xpos` (body 1), which MuJoCo
//! last computed inside the final substep, so it lags qpos by one substep: Gymnasium reads it
//! that way and so do we. v4 (with its default `use_contact_forces=False`) observes qpos[2:] and
//! qvel (27 values) and has no contact cost; v5 adds the clipped external contact forces of
//! bodies 1..14 (78 values) to the observation, subtracts a contact cost, pays no healthy reward
//! on the terminating step, and reports x/y position from qpos instead of the torso.
use super::Data;
use super::family::{
    Family, Noise, Outcome, Transition, Version, clip, control_cost, norm, numpy_sum,
};

const FORWARD_REWARD_WEIGHT: f64 = 1.0;
const CTRL_COST_WEIGHT: f64 = 0.5;
const CONTACT_COST_WEIGHT: f64 = 5e-4;
const HEALTHY_REWARD: f64 = 1.0;
const HEALTHY_Z: (f64, f64) = (0.2, 1.0);
/// `contact_force_range`: cfrc_ext is clipped to ±1 before it is observed or costed.
const CONTACT_FORCE_CLIP: f64 = 1.0;
const RESET_NOISE_SCALE: f64 = 0.1;
/// The torso, whose position the velocities difference (v4: `get_body_com("torso")`, v5: `main_body=1`).
const TORSO: usize = 1;
/// 14 bodies (world included) x 6 force components.
const CONTACT_VALUES: usize = 14 * 6;

pub(crate) struct Ant {
    version: Version,
}

impl Ant {
    pub(crate) fn new(version: Version) -> Self {
        Self { version }
    }
}

/// Gymnasium's `contact_cost`: the weight times numpy's sum of the squared clipped forces of all
/// 14 bodies, summed in numpy's order.
fn contact_cost(data: &Data) -> f64 {
    let mut squares = [0.0; CONTACT_VALUES];
    for (square, &force) in squares.iter_mut().zip(data.cfrc_ext().as_flattened()) {
        let force = clip(force, CONTACT_FORCE_CLIP);
        *square = force * force;
    }
    CONTACT_COST_WEIGHT * numpy_sum(&squares)
}

fn is_healthy(data: &Data) -> bool {
    let finite = data.qpos().iter().chain(data.qvel()).all(|s| s.is_finite());
    let z = data.qpos()[2];
    finite && HEALTHY_Z.0 <= z && z <= HEALTHY_Z.1
}

impl Family for Ant {
    fn xml(&self) -> &'static str {
        "ant.xml"
    }
    fn frame_skip(&self) -> usize {
        5
    }
    fn obs_dim(&self) -> usize {
        match self.version {
            Version::V4 => 27,
            Version::V5 => 27 + CONTACT_VALUES - 6,
        }
    }
    fn reset_noise(&self) -> (Noise, Noise) {
        (
            Noise::Uniform(RESET_NOISE_SCALE),
            Noise::Normal(RESET_NOISE_SCALE),
        )
    }
    fn reads_contact_forces(&self) -> bool {
        self.version == Version::V5
    }
    fn position(&self, data: &Data) -> [f64; 2] {
        let [x, y, _] = data.xpos()[TORSO];
        [x, y]
    }
    /// qpos without the x and y position, qvel, and (v5) the clipped cfrc_ext of bodies 1..14.
    fn observe(&self, data: &Data, obs: &mut Vec<f64>) {
        obs.extend_from_slice(&data.qpos()[2..]);
        obs.extend_from_slice(data.qvel());
        if self.version == Version::V5 {
            let forces = data.cfrc_ext()[1..].as_flattened();
            obs.extend(forces.iter().map(|&f| clip(f, CONTACT_FORCE_CLIP)));
        }
    }
    fn outcome(&self, step: &Transition) -> Outcome {
        let xy = self.position(step.data);
        let x_velocity = (xy[0] - step.before[0]) / step.dt;
        let y_velocity = (xy[1] - step.before[1]) / step.dt;
        let healthy = is_healthy(step.data);
        let ctrl_cost = control_cost(CTRL_COST_WEIGHT, step.action);
        match self.version {
            Version::V4 => {
                let forward_reward = x_velocity;
                let reward = (forward_reward + HEALTHY_REWARD) - f64::from(ctrl_cost);
                let info = vec![
                    ("reward_forward", forward_reward),
                    ("reward_ctrl", f64::from(-ctrl_cost)),
                    ("reward_survive", HEALTHY_REWARD),
                    ("x_position", xy[0]),
                    ("y_position", xy[1]),
                    ("distance_from_origin", norm(xy)),
                    ("x_velocity", x_velocity),
                    ("y_velocity", y_velocity),
                    ("forward_reward", forward_reward),
                ];
                Outcome {
                    reward,
                    terminated: !healthy,
                    info,
                }
            }
            Version::V5 => {
                let forward_reward = x_velocity * FORWARD_REWARD_WEIGHT;
                let healthy_reward = f64::from(u8::from(healthy)) * HEALTHY_REWARD;
                let contact_cost = contact_cost(step.data);
                let costs = f64::from(ctrl_cost) + contact_cost;
                let reward = (forward_reward + healthy_reward) - costs;
                let qpos = step.data.qpos();
                let info = vec![
                    ("x_position", qpos[0]),
                    ("y_position", qpos[1]),
                    ("distance_from_origin", norm([qpos[0], qpos[1]])),
                    ("x_velocity", x_velocity),
                    ("y_velocity", y_velocity),
                    ("reward_forward", forward_reward),
                    ("reward_ctrl", f64::from(-ctrl_cost)),
                    ("reward_contact", -contact_cost),
                    ("reward_survive", healthy_reward),
                ];
                Outcome {
                    reward,
                    terminated: !healthy,
                    info,
                }
            }
        }
    }
    /// The observation starts with the torso height qpos[2]. It lacks qpos[0..2], so a non-finite
    /// x or y position alone goes unnoticed; non-finite values anywhere in the observation count.
    fn terminated_from_obs(&self, obs: &[f32]) -> bool {
        let z = f64::from(obs[0]);
        let finite = obs.iter().all(|o| o.is_finite());
        !(finite && HEALTHY_Z.0 <= z && z <= HEALTHY_Z.1)
    }
}
