//! The replay buffer: every real transition, in one packed tensor.
//!
//! A row is `[obs (D) | action (A) | reward | terminated | next_obs (D)]`, so `obs ‖ action`, the
//! critics' input, is a view of a sampled row range and needs no concatenation. Sampling gathers rows
//! with one `index_select` into a batch buffer the caller owns ([`Sampler`]), allocated once.
//! Uniform sampling with replacement, like Stable-Baselines3's `ReplayBuffer`.
//!
//! This module stores and samples; it never interprets a transition (truncation is decided by the
//! training loop, which stores `terminated` only).
use rand::Rng as _;
use tch::{Device, Kind, Tensor};

use crate::nn::Rng;

/// What went wrong restoring a buffer from a checkpoint.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error(
        "replay data of shape {found:?} does not fit a buffer of {capacity} rows of width {width}"
    )]
    Shape {
        found: Vec<i64>,
        capacity: usize,
        width: usize,
    },
}

/// A ring buffer of transitions; once full, the oldest are overwritten.
pub struct ReplayBuffer {
    data: Tensor,
    capacity: usize,
    obs_dim: usize,
    action_dim: usize,
    len: usize,
    next: usize,
    row: Vec<f32>,
}

/// A minibatch: views into a [`Sampler`]'s buffer, valid until it samples again.
/// Leading dimensions are `[B]`, or `[M, B]` for [`Sampler::stacked`].
pub struct Batch {
    pub obs: Tensor,
    /// In [-1, 1], the policy's action space.
    pub actions: Tensor,
    pub rewards: Tensor,
    pub next_obs: Tensor,
    /// 1 where the episode terminated (no bootstrap), 0 otherwise, time-limit truncation included.
    pub terminated: Tensor,
    /// `obs ‖ actions`, the critics' input, without a copy.
    pub obs_actions: Tensor,
}

impl ReplayBuffer {
    pub fn new(capacity: usize, obs_dim: usize, action_dim: usize, device: Device) -> Self {
        let width = 2 * obs_dim + action_dim + 2;
        let data = Tensor::zeros([capacity as i64, width as i64], (Kind::Float, device));
        Self {
            data,
            capacity,
            obs_dim,
            action_dim,
            len: 0,
            next: 0,
            row: vec![0.0; width],
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// Floats in one stored row: s, a, r, terminated, s'.
    pub fn width(&self) -> usize {
        self.row.len()
    }

    /// Stores one transition. `action` is in [-1, 1]; `terminated` is true only when the task
    /// terminated (not when the time limit cut the episode).
    pub fn push(
        &mut self,
        obs: &[f32],
        action: &[f32],
        reward: f32,
        terminated: bool,
        next_obs: &[f32],
    ) {
        let (d, a) = (self.obs_dim, self.action_dim);
        assert!(
            obs.len() == d && next_obs.len() == d && action.len() == a,
            "transition dims do not match the buffer"
        );
        self.row[..d].copy_from_slice(obs);
        self.row[d..d + a].copy_from_slice(action);
        self.row[d + a] = reward;
        self.row[d + a + 1] = if terminated { 1.0 } else { 0.0 };
        self.row[d + a + 2..].copy_from_slice(next_obs);
        let src = Tensor::from_slice(&self.row);
        self.data.get(self.next as i64).copy_(&src);
        self.next = (self.next + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
    }

    /// Every stored observation, `[len, D]` (for normalisers and export calibration).
    pub fn states(&self) -> Tensor {
        self.data
            .narrow(0, 0, self.len as i64)
            .narrow(1, 0, self.obs_dim as i64)
    }

    /// The successor of every stored observation, `[len, D]`, row for row with [`Self::states`].
    pub fn next_states(&self) -> Tensor {
        let d = self.obs_dim as i64;
        self.data
            .narrow(0, 0, self.len as i64)
            .narrow(1, d + self.action_dim as i64 + 2, d)
    }

    /// The `n` most recently stored observations (fewer when fewer are stored), oldest first,
    /// `K x D` row-major (a controller's calibration states).
    pub fn recent_states(&self, n: usize) -> Vec<f32> {
        let k = n.min(self.len);
        let rows: Vec<i64> = (0..k)
            .map(|i| ((self.next + self.capacity - k + i) % self.capacity) as i64)
            .collect();
        let index = Tensor::from_slice(&rows).to_device(self.data.device());
        let states = self
            .data
            .index_select(0, &index)
            .narrow(1, 0, self.obs_dim as i64);
        crate::nn::to_vec(&states)
    }

    /// Every stored row, `[len, width]`, for checkpoints.
    pub fn rows(&self) -> Tensor {
        self.data.narrow(0, 0, self.len as i64)
    }

    /// The ring position: the row the next transition overwrites.
    pub fn cursor(&self) -> usize {
        self.next
    }

    /// Restores rows saved by [`Self::rows`] and the ring position.
    pub fn restore(&mut self, rows: &Tensor, cursor: usize) -> Result<(), ReplayError> {
        let size = rows.size();
        let fits = size.len() == 2
            && size[1] == self.width() as i64
            && size[0] as usize <= self.capacity
            && cursor < self.capacity
            && (size[0] as usize == self.capacity || cursor == size[0] as usize);
        if !fits {
            return Err(ReplayError::Shape {
                found: size,
                capacity: self.capacity,
                width: self.width(),
            });
        }
        self.len = size[0] as usize;
        self.next = cursor;
        self.data.narrow(0, 0, self.len as i64).copy_(rows);
        Ok(())
    }

    /// Splits gathered rows `[.., width]` into a [`Batch`] of views.
    pub fn split(&self, rows: &Tensor) -> Batch {
        let (d, a) = (self.obs_dim as i64, self.action_dim as i64);
        let last = rows.dim() as i64 - 1;
        Batch {
            obs: rows.narrow(last, 0, d),
            actions: rows.narrow(last, d, a),
            rewards: rows.narrow(last, d + a, 1),
            terminated: rows.narrow(last, d + a + 1, 1),
            next_obs: rows.narrow(last, d + a + 2, d),
            obs_actions: rows.narrow(last, 0, d + a),
        }
    }
}

/// Preallocated index and batch buffers for drawing minibatches of a fixed size.
pub struct Sampler {
    members: usize,
    batch_size: usize,
    indices: Vec<i64>,
    index: Tensor,
    rows: Tensor,
}

impl Sampler {
    /// For minibatches of `batch_size` transitions.
    pub fn new(buffer: &ReplayBuffer, batch_size: usize) -> Self {
        Self::stacked(buffer, 1, batch_size)
    }

    /// For `members` independent minibatches at once (one bootstrap draw per ensemble member), as
    /// a `[members, batch_size, ..]` batch.
    pub fn stacked(buffer: &ReplayBuffer, members: usize, batch_size: usize) -> Self {
        let n = members * batch_size;
        let device = buffer.data.device();
        Self {
            members,
            batch_size,
            indices: vec![0; n],
            index: Tensor::zeros([n as i64], (Kind::Int64, device)),
            rows: Tensor::zeros([n as i64, buffer.width() as i64], (Kind::Float, device)),
        }
    }

    /// Draws the rows [`Sampler::sample`] returns into `rows` (`[members * batch_size, width]`,
    /// contiguous).
    fn sample_into(&mut self, buffer: &ReplayBuffer, rng: &mut Rng, rows: &Tensor) {
        assert!(!buffer.is_empty(), "sampling from an empty replay buffer");
        for i in self.indices.iter_mut() {
            *i = rng.random_range(0..buffer.len) as i64;
        }
        self.index.copy_(&Tensor::from_slice(&self.indices));
        let _ = buffer.data.index_select_out(rows, 0, &self.index);
    }

    /// Draws rows uniformly with replacement. Panics on an empty buffer (a loop bug, not user input).
    pub fn sample(&mut self, buffer: &ReplayBuffer, rng: &mut Rng) -> Batch {
        self.sample_into(buffer, rng, &self.rows.shallow_clone());
        if self.members == 1 {
            buffer.split(&self.rows)
        } else {
            buffer.split(
                &self
                    .rows
                    .view([self.members as i64, self.batch_size as i64, -1]),
            )
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::{rng, to_vec};

    fn filled(capacity: usize, n: usize) -> ReplayBuffer {
        let mut buffer = ReplayBuffer::new(capacity, 2, 1, Device::Cpu);
        for i in 0..n {
            let x = i as f32;
            buffer.push(
                &[x, -x],
                &[x / 100.0],
                10.0 * x,
                i % 3 == 0,
                &[x + 0.5, -x - 0.5],
            );
        }
        buffer
    }

    #[test]
    fn sampled_rows_are_whole_stored_transitions() {
        let buffer = filled(100, 50);
        let mut sampler = Sampler::new(&buffer, 64);
        let batch = sampler.sample(&buffer, &mut rng(7, 0));
        let (obs, act, rew, term, next) = (
            to_vec(&batch.obs),
            to_vec(&batch.actions),
            to_vec(&batch.rewards),
            to_vec(&batch.terminated),
            to_vec(&batch.next_obs),
        );
        assert_eq!(batch.obs_actions.size(), [64, 3]);
        for j in 0..64 {
            let x = obs[2 * j];
            assert!((0.0..50.0).contains(&x) && x.fract() == 0.0);
            assert_eq!(obs[2 * j + 1], -x);
            assert_eq!(act[j], x / 100.0);
            assert_eq!(rew[j], 10.0 * x);
            assert_eq!(
                term[j],
                if (x as usize).is_multiple_of(3) {
                    1.0
                } else {
                    0.0
                }
            );
            assert_eq!((next[2 * j], next[2 * j + 1]), (x + 0.5, -x - 0.5));
        }
    }

    #[test]
    fn full_buffer_overwrites_the_oldest() {
        let buffer = filled(10, 25);
        assert_eq!(buffer.len(), 10);
        let mut states = to_vec(&buffer.states());
        states.retain(|v| *v >= 0.0);
        states.sort_by(f32::total_cmp);
        assert_eq!(states, (15..25).map(|i| i as f32).collect::<Vec<_>>());
    }

    #[test]
    fn sampling_is_uniform_over_stored_rows() {
        let buffer = filled(1000, 4);
        let mut sampler = Sampler::new(&buffer, 4000);
        let obs = to_vec(&sampler.sample(&buffer, &mut rng(8, 0)).obs);
        for i in 0..4 {
            let count = obs.iter().step_by(2).filter(|&&x| x == i as f32).count();
            assert!(
                (850..1150).contains(&count),
                "row {i} drawn {count} times of 4000"
            );
        }
    }

    #[test]
    fn stacked_sampler_draws_independent_minibatches() {
        let buffer = filled(100, 100);
        let mut sampler = Sampler::stacked(&buffer, 3, 32);
        let batch = sampler.sample(&buffer, &mut rng(9, 0));
        assert_eq!(batch.obs.size(), [3, 32, 2]);
        assert_eq!(batch.rewards.size(), [3, 32, 1]);
        assert!(!batch.obs.get(0).equal(&batch.obs.get(1)));
    }

    #[test]
    fn restored_buffer_samples_like_the_original() {
        let original = filled(30, 40);
        let mut restored = ReplayBuffer::new(30, 2, 1, Device::Cpu);
        restored
            .restore(&original.rows().copy(), original.cursor())
            .unwrap();
        let (mut a, mut b) = (Sampler::new(&original, 16), Sampler::new(&restored, 16));
        assert!(
            a.sample(&original, &mut rng(1, 0))
                .obs
                .equal(&b.sample(&restored, &mut rng(1, 0)).obs)
        );
        let mut wrong = ReplayBuffer::new(30, 3, 1, Device::Cpu);
        assert!(wrong.restore(&original.rows(), original.cursor()).is_err());
    }
}
