//! What distinguishes one task family from another, and the arithmetic they share with Gymnasium.
//!
//! A family (one file each) owns its model file, observation, reward terms and termination rule
//! for both Gymnasium versions. It never touches the episode clock, the RNG or the stepping
//! itself: those are `Task`'s, and identical for every family.
use super::Data;

/// The Gymnasium version of an id.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Version {
    V4,
    V5,
}

/// A reset-noise distribution added to the default pose, as Gymnasium's `reset_model` draws it.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Noise {
    /// `np_random.uniform(-scale, scale)`.
    Uniform(f64),
    /// `scale * np_random.standard_normal()`.
    Normal(f64),
}

/// One step as a family sees it: the data after the MuJoCo steps, and what it read before.
pub(crate) struct Transition<'a> {
    pub data: &'a Data,
    /// [`Family::position`] before the step.
    pub before: [f64; 2],
    pub action: &'a [f32],
    pub dt: f64,
}

/// What a family computes from a [`Transition`].
pub(crate) struct Outcome {
    pub reward: f64,
    pub terminated: bool,
    pub info: Vec<(&'static str, f64)>,
}

pub(crate) trait Family: Send + Sync {
    /// The model file in the Gymnasium assets folder.
    fn xml(&self) -> &'static str;
    fn frame_skip(&self) -> usize;
    fn obs_dim(&self) -> usize;
    /// Noise on qpos, then on qvel.
    fn reset_noise(&self) -> (Noise, Noise);
    /// Whether the task reads `cfrc_ext`, which needs `mj_rnePostConstraint` after the step.
    fn reads_contact_forces(&self) -> bool {
        false
    }
    /// The planar position the family's velocity terms difference across a step ([0, 0] for
    /// families that have none).
    fn position(&self, data: &Data) -> [f64; 2];
    /// Appends the observation of the current state to `obs` (which is empty).
    fn observe(&self, data: &Data, obs: &mut Vec<f64>);
    fn outcome(&self, step: &Transition) -> Outcome;
    fn terminated_from_obs(&self, obs: &[f32]) -> bool;
}

/// Gymnasium's `weight * np.sum(np.square(action))` on a float32 action: numpy keeps the squares,
/// their sum and the product in float32 (NEP 50 makes the Python-float weight float32 too).
pub(crate) fn control_cost(weight: f64, action: &[f32]) -> f32 {
    // Ant's 8 actions are the widest of these tasks.
    let mut squares = [0.0f32; 8];
    let squares = &mut squares[..action.len()];
    for (square, &a) in squares.iter_mut().zip(action) {
        *square = a * a;
    }
    weight as f32 * numpy_sum(squares)
}

/// `np.sum` of a contiguous 1-d array, in numpy's exact summation order (`pairwise_sum` in
/// numpy's `loops_utils.h`): sequential below 8 values, eight interleaved partial sums up to
/// 128, halves of a multiple of 8 above. The reduction starts from the identity 0.
pub(crate) fn numpy_sum<T>(values: &[T]) -> T
where
    T: Copy + Default + std::ops::Add<Output = T>,
{
    T::default() + pairwise_sum(values)
}

fn pairwise_sum<T>(a: &[T]) -> T
where
    T: Copy + Default + std::ops::Add<Output = T>,
{
    const BLOCK: usize = 128;
    let n = a.len();
    if n < 8 {
        a.iter().fold(T::default(), |sum, &x| sum + x)
    } else if n <= BLOCK {
        let mut r = [a[0], a[1], a[2], a[3], a[4], a[5], a[6], a[7]];
        let whole = n - n % 8;
        for chunk in a[8..whole].chunks_exact(8) {
            for (r, &x) in r.iter_mut().zip(chunk) {
                *r = *r + x;
            }
        }
        let sum = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        a[whole..].iter().fold(sum, |sum, &x| sum + x)
    } else {
        let half = n / 2;
        let half = half - half % 8;
        pairwise_sum(&a[..half]) + pairwise_sum(&a[half..])
    }
}

/// `np.clip(x, -limit, limit)`.
pub(crate) fn clip(x: f64, limit: f64) -> f64 {
    x.clamp(-limit, limit)
}

/// `np.linalg.norm(xy, ord=2)`: numpy computes `sqrt(xy.dot(xy))`, and OpenBLAS's dot of two
/// values on an FMA-capable x86-64 is `fma(y, y, x * x)` (verified bit for bit on the fixtures).
pub(crate) fn norm([x, y]: [f64; 2]) -> f64 {
    y.mul_add(y, x * x).sqrt()
}

/// Hopper and Walker2d share their reward and info (`hopper_v*.py`, `walker2d_v*.py`): forward
/// velocity of qpos[0] plus the healthy reward minus the f32 control cost (weights 1, 1, 1e-3),
/// with v4 paying the healthy reward on the terminating step too and v5 not.
pub(crate) fn planar_walker_outcome(version: Version, step: &Transition, healthy: bool) -> Outcome {
    const FORWARD_REWARD_WEIGHT: f64 = 1.0;
    const CTRL_COST_WEIGHT: f64 = 1e-3;
    const HEALTHY_REWARD: f64 = 1.0;
    let qpos = step.data.qpos();
    let x_position = qpos[0];
    let x_velocity = (x_position - step.before[0]) / step.dt;
    let ctrl_cost = control_cost(CTRL_COST_WEIGHT, step.action);
    let forward_reward = FORWARD_REWARD_WEIGHT * x_velocity;
    let healthy_reward = match version {
        Version::V4 => HEALTHY_REWARD,
        Version::V5 => f64::from(u8::from(healthy)) * HEALTHY_REWARD,
    };
    let reward = (forward_reward + healthy_reward) - f64::from(ctrl_cost);
    let info = match version {
        Version::V4 => vec![("x_position", x_position), ("x_velocity", x_velocity)],
        Version::V5 => vec![
            ("x_position", x_position),
            (
                "z_distance_from_origin",
                qpos[1] - step.data.model().qpos0()[1],
            ),
            ("x_velocity", x_velocity),
            ("reward_forward", forward_reward),
            ("reward_ctrl", f64::from(-ctrl_cost)),
            ("reward_survive", healthy_reward),
        ],
    };
    Outcome {
        reward,
        terminated: !healthy,
        info,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numpy_sum_of_eight_uses_the_pairwise_tree() {
        let a = [1e8f32, 1.0, -1e8, 1.0, 0.5, 0.25, 0.125, 0.0625];
        let tree = ((a[0] + a[1]) + (a[2] + a[3])) + ((a[4] + a[5]) + (a[6] + a[7]));
        let sequential = a.iter().fold(0.0f32, |s, &x| s + x);
        assert_ne!(
            tree, sequential,
            "the example must tell the two orders apart"
        );
        assert_eq!(numpy_sum(&a), tree);
    }

    #[test]
    fn numpy_sum_adds_the_tail_after_the_tree() {
        let a: Vec<f64> = (0..84).map(|i| 1.0 / f64::from(i + 1)).collect();
        let mut r = [0.0; 8];
        r.copy_from_slice(&a[..8]);
        for chunk in a[8..80].chunks_exact(8) {
            for (r, x) in r.iter_mut().zip(chunk) {
                *r += x;
            }
        }
        let tree = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        let expected = a[80..].iter().fold(tree, |s, x| s + x);
        assert_eq!(numpy_sum(&a).to_bits(), expected.to_bits());
    }
}
