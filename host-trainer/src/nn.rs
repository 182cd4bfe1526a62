//! Networks on flat parameter buffers, their Adam, and the seeded noise the agent consumes.
//!
//! Each network keeps every parameter in one contiguous tensor; layer weights and biases are autograd
//! leaves that are views into it. The optimiser and the Polyak average are therefore a handful of
//! tensor ops over one buffer instead of a loop over layers, and nothing is allocated per update.
//! Initial weights and all sampling noise come from the run's own [`Rng`], so a run is a function of
//! its seed on any device and its full random state fits in a checkpoint.
//!
//! This module owns layouts and arithmetic; it never decides what a network is for.
use rand::{Rng as _, SeedableRng};
use rand_distr::StandardNormal;
use tch::{Device, Kind, Tensor};

/// The run's random generator: small, fast, serialisable (for checkpoints).
pub type Rng = rand_pcg::Pcg64Mcg;

/// A generator for one purpose, derived from the run seed and a stream label, so that adding a
/// consumer does not shift the numbers another one sees.
pub fn rng(seed: u64, stream: u64) -> Rng {
    Rng::seed_from_u64(seed ^ stream.wrapping_mul(0x9E37_79B9_7F4A_7C15))
}

/// Fills `out` with independent standard normal samples.
pub fn fill_normal(rng: &mut Rng, out: &mut [f32]) {
    for x in out {
        *x = rng.sample(StandardNormal);
    }
}

/// A `[rows, cols]` tensor of standard normal samples from `rng`, on `device`.
pub fn normal(rng: &mut Rng, rows: usize, cols: usize, device: Device) -> Tensor {
    let mut values = vec![0f32; rows * cols];
    fill_normal(rng, &mut values);
    Tensor::from_slice(&values)
        .view([rows as i64, cols as i64])
        .to_device(device)
}

/// All parameters of one network in one buffer.
///
/// `flat` owns the storage; `leaves` are the per-layer views autograd differentiates with respect to.
pub struct Params {
    flat: Tensor,
    leaves: Vec<Tensor>,
    grad: Tensor,
}

impl Params {
    /// Lays out tensors of the given shapes one after another, each filled with U(-bound, bound) from
    /// `rng` (bounds given per tensor: torch's `nn.Linear` uses 1/sqrt(fan_in) for weight and bias).
    pub fn uniform(shapes: &[(Vec<i64>, f64)], rng: &mut Rng, device: Device) -> Self {
        let total: i64 = shapes.iter().map(|(s, _)| s.iter().product::<i64>()).sum();
        let mut values = Vec::with_capacity(total as usize);
        for (shape, bound) in shapes {
            let n: i64 = shape.iter().product();
            values.extend((0..n).map(|_| rng.random_range(-*bound..*bound) as f32));
        }
        let flat = Tensor::from_slice(&values).to_device(device);
        Self::from_flat(flat, shapes.iter().map(|(s, _)| s.clone()).collect())
    }

    /// Parameters over an existing buffer, laid out as `shapes` one after another (leaves are views
    /// into `flat` that require gradients).
    pub fn from_flat(flat: Tensor, shapes: Vec<Vec<i64>>) -> Self {
        let mut offset = 0;
        let leaves = tch::no_grad(|| {
            shapes
                .iter()
                .map(|shape| {
                    let n: i64 = shape.iter().product();
                    let view = flat.narrow(0, offset, n).view(shape.as_slice());
                    offset += n;
                    view.set_requires_grad(true)
                })
                .collect()
        });
        let grad = flat.zeros_like();
        Self { flat, leaves, grad }
    }

    /// A second network with the same layout and values (e.g. a target network); it is not trained
    /// by gradients, so its leaves do not require them.
    pub fn duplicate(&self) -> Self {
        let shapes = self.leaves.iter().map(|l| l.size()).collect();
        let copy = Self::from_flat(tch::no_grad(|| self.flat.copy()), shapes);
        copy.set_trainable(false);
        copy
    }

    /// The parameter tensors, in layout order.
    pub fn leaves(&self) -> &[Tensor] {
        &self.leaves
    }

    /// The whole buffer (for checkpoints and export).
    pub fn flat(&self) -> &Tensor {
        &self.flat
    }

    /// Number of scalar parameters.
    pub fn len(&self) -> i64 {
        self.flat.numel() as i64
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Overwrites the values from a buffer of the same length (checkpoint restore).
    pub fn load(&mut self, flat: &Tensor) -> Result<(), String> {
        if flat.size() != self.flat.size() {
            return Err(format!(
                "expected {:?} parameters, found {:?}",
                self.flat.size(),
                flat.size()
            ));
        }
        tch::no_grad(|| self.flat.copy_(flat));
        Ok(())
    }

    /// Turns gradient tracking of every leaf on or off. Off while another network's loss runs through
    /// this one (the actor's loss through the critics) so autograd neither saves nor computes for it.
    pub fn set_trainable(&self, on: bool) {
        for leaf in &self.leaves {
            let _ = leaf.set_requires_grad(on);
        }
    }

    /// Computes d loss / d params into the flat gradient buffer and returns it.
    pub fn gradient(&mut self, loss: &Tensor) -> &Tensor {
        gradients(loss, &mut [&mut *self]);
        &self.grad
    }

    /// Tensors of the given shapes, each filled with one constant (e.g. learnt bounds that start at
    /// a prior value), laid out like [`Params::uniform`].
    pub fn filled(shapes: &[(Vec<i64>, f64)], device: Device) -> Self {
        let mut values = Vec::new();
        for (shape, value) in shapes {
            let n: i64 = shape.iter().product();
            values.extend(std::iter::repeat_n(*value as f32, n as usize));
        }
        let flat = Tensor::from_slice(&values).to_device(device);
        Self::from_flat(flat, shapes.iter().map(|(s, _)| s.clone()).collect())
    }

    /// Moves every value a fraction `tau` towards `online`: target <- (1 - tau) target + tau online.
    pub fn polyak_towards(&mut self, online: &Params, tau: f64) {
        tch::no_grad(|| {
            let _ = self.flat.lerp_(&online.flat, tau);
        });
    }
}

/// d loss / d params for several parameter sets in one backward pass, each into its own flat
/// gradient buffer (one loss over a network and its auxiliary parameters, e.g. the world model's
/// learnt log-variance bounds).
pub fn gradients(loss: &Tensor, params: &mut [&mut Params]) {
    let leaves: Vec<Tensor> = params
        .iter()
        .flat_map(|p| p.leaves.iter().map(Tensor::shallow_clone))
        .collect();
    let mut grads = Tensor::run_backward(&[loss], &leaves, false, false).into_iter();
    for p in params.iter_mut() {
        let flat: Vec<Tensor> = grads
            .by_ref()
            .take(p.leaves.len())
            .map(|g| g.reshape(-1))
            .collect();
        let _ = Tensor::cat_out(&p.grad, &flat, 0);
    }
}

/// One gradient step on `loss`: one backward pass into every set's gradient buffer, then each
/// set's optimiser step.
pub fn descend(loss: &Tensor, sets: Vec<(&mut Params, &mut Adam)>) {
    let (mut params, adams): (Vec<&mut Params>, Vec<&mut Adam>) = sets.into_iter().unzip();
    gradients(loss, &mut params);
    for (p, adam) in params.into_iter().zip(adams) {
        adam.step(p);
    }
}

/// Adam (Kingma & Ba) on one flat buffer, written out so each step is a fixed sequence of in-place
/// ops; numerically PyTorch's `torch.optim.Adam` (eps outside the square root, bias-corrected).
pub struct Adam {
    lr: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
    step: i64,
    m: Tensor,
    v: Tensor,
    scratch: Tensor,
}

impl Adam {
    /// torch's defaults: betas (0.9, 0.999), eps 1e-8.
    pub fn new(params: &Params, lr: f64) -> Self {
        let zeros = || params.flat.zeros_like();
        Self {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            step: 0,
            m: zeros(),
            v: zeros(),
            scratch: zeros(),
        }
    }

    /// One update of `params` from its gradient buffer (filled by [`Params::gradient`]).
    pub fn step(&mut self, params: &mut Params) {
        self.step += 1;
        let t = self.step as f64;
        let step_size = self.lr / (1.0 - self.beta1.powf(t));
        let bias_correction2_sqrt = (1.0 - self.beta2.powf(t)).sqrt();
        tch::no_grad(|| {
            let g = &params.grad;
            let _ = self.m.lerp_(g, 1.0 - self.beta1);
            let _ = g.mul_out(&self.scratch, g);
            let _ = self.v.lerp_(&self.scratch, 1.0 - self.beta2);
            // p -= step_size * m / (sqrt(v) / bc2 + eps), folded so one addcdiv_ applies it.
            let _ = self.v.sqrt_out(&self.scratch);
            let _ = self
                .scratch
                .g_mul_scalar_(-1.0 / (step_size * bias_correction2_sqrt));
            let _ = self.scratch.g_add_scalar_(-self.eps / step_size);
            let _ = params.flat.addcdiv_(&self.m, &self.scratch);
        });
    }

    /// Moment buffers and step count, for checkpoints.
    pub fn state(&self) -> (Tensor, Tensor, i64) {
        (self.m.shallow_clone(), self.v.shallow_clone(), self.step)
    }

    /// Sets the step count (bias correction) after the moments were restored in place through the
    /// tensors [`Adam::state`] returned, which share their storage.
    pub fn set_steps(&mut self, step: i64) {
        self.step = step;
    }

    pub fn load_state(&mut self, m: &Tensor, v: &Tensor, step: i64) -> Result<(), String> {
        if m.size() != self.m.size() || v.size() != self.v.size() {
            return Err(format!(
                "optimiser state of {:?} values, expected {:?}",
                m.size(),
                self.m.size()
            ));
        }
        tch::no_grad(|| {
            self.m.copy_(m);
            self.v.copy_(v);
        });
        self.step = step;
        Ok(())
    }
}

/// Adam on one scalar (the log temperature), in plain arithmetic: a tensor would cost more than
/// the update.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ScalarAdam {
    pub lr: f64,
    pub m: f64,
    pub v: f64,
    pub step: i64,
}

impl ScalarAdam {
    pub fn new(lr: f64) -> Self {
        Self {
            lr,
            m: 0.0,
            v: 0.0,
            step: 0,
        }
    }

    /// Returns `x` after one Adam step along gradient `g`.
    pub fn step(&mut self, x: f64, g: f64) -> f64 {
        let (beta1, beta2, eps) = (0.9f64, 0.999f64, 1e-8);
        self.step += 1;
        let t = self.step as f64;
        self.m = beta1 * self.m + (1.0 - beta1) * g;
        self.v = beta2 * self.v + (1.0 - beta2) * g * g;
        let step_size = self.lr / (1.0 - beta1.powf(t));
        x - step_size * self.m / (self.v.sqrt() / (1.0 - beta2.powf(t)).sqrt() + eps)
    }
}

/// A fully connected ReLU network `x -> W x + b` per layer, ReLU between layers and, when
/// `relu_last`, after the last one too. Weights are `[out, in]` like torch's `Linear.weight`.
pub struct Mlp {
    pub params: Params,
    dims: Vec<usize>,
    relu_last: bool,
}

impl Mlp {
    /// `dims` = [input, hidden..., output], torch's default `nn.Linear` initialisation.
    pub fn new(dims: &[usize], relu_last: bool, rng: &mut Rng, device: Device) -> Self {
        let shapes: Vec<(Vec<i64>, f64)> = dims
            .windows(2)
            .flat_map(|w| {
                let bound = 1.0 / (w[0] as f64).sqrt();
                [
                    (vec![w[1] as i64, w[0] as i64], bound),
                    (vec![w[1] as i64], bound),
                ]
            })
            .collect();
        Self {
            params: Params::uniform(&shapes, rng, device),
            dims: dims.to_vec(),
            relu_last,
        }
    }

    pub fn forward(&self, x: &Tensor) -> Tensor {
        let leaves = self.params.leaves();
        let layers = leaves.len() / 2;
        let mut h = x.shallow_clone();
        for i in 0..layers {
            h = h.linear(&leaves[2 * i], Some(&leaves[2 * i + 1]));
            if i + 1 < layers || self.relu_last {
                h = h.relu();
            }
        }
        h
    }

    /// [input, hidden..., output].
    pub fn dims(&self) -> &[usize] {
        &self.dims
    }

    /// Layer `i`'s (weight `[out][in]` row-major, bias) as host vectors.
    pub fn layer(&self, i: usize) -> (Vec<f32>, Vec<f32>) {
        let leaves = self.params.leaves();
        (to_vec(&leaves[2 * i]), to_vec(&leaves[2 * i + 1]))
    }
}

/// K independent MLPs evaluated together with batched matmuls: input `[K, B, in]` -> `[K, B, out]`.
/// Twin critics are K = 2; layer weights are stored `[K, in, out]` for `baddbmm`.
pub struct StackedMlp {
    pub params: Params,
    dims: Vec<usize>,
}

impl StackedMlp {
    pub fn new(k: usize, dims: &[usize], rng: &mut Rng, device: Device) -> Self {
        // Each member draws exactly the numbers a lone `Mlp` would, then the [out, in] blocks are
        // transposed into the batched layout.
        let members: Vec<Mlp> = (0..k)
            .map(|_| Mlp::new(dims, false, rng, Device::Cpu))
            .collect();
        let mut shapes = Vec::new();
        let mut values: Vec<Tensor> = Vec::new();
        for layer in 0..dims.len() - 1 {
            let ws: Vec<Tensor> = members
                .iter()
                .map(|m| m.params.leaves()[2 * layer].detach().t_copy())
                .collect();
            let bs: Vec<Tensor> = members
                .iter()
                .map(|m| m.params.leaves()[2 * layer + 1].detach().unsqueeze(0))
                .collect();
            let (i, o) = (dims[layer] as i64, dims[layer + 1] as i64);
            shapes.push(vec![k as i64, i, o]);
            shapes.push(vec![k as i64, 1, o]);
            values.push(Tensor::stack(&ws, 0).view(-1));
            values.push(Tensor::stack(&bs, 0).view(-1));
        }
        let flat = Tensor::cat(&values, 0).to_device(device);
        Self {
            params: Params::from_flat(flat, shapes),
            dims: dims.to_vec(),
        }
    }

    pub fn forward(&self, x: &Tensor) -> Tensor {
        stacked_forward(self.params.leaves(), x)
    }

    /// Member `k` alone: `x[1, B, in]` -> `[1, B, out]`, the same arithmetic as its slice of
    /// [`StackedMlp::forward`].
    pub fn forward_member(&self, x: &Tensor, k: usize) -> Tensor {
        stacked_forward(&members(self.params.leaves(), k as i64, 1), x)
    }

    /// The members' layer weights `[K, in, out]`, first layer first (biases excluded).
    pub fn weights(&self) -> impl Iterator<Item = &Tensor> {
        self.params.leaves().iter().step_by(2)
    }

    /// The members' layer biases `[K, 1, out]`, first layer first.
    pub fn biases(&self) -> impl Iterator<Item = &Tensor> {
        self.params.leaves().iter().skip(1).step_by(2)
    }

    pub fn dims(&self) -> &[usize] {
        &self.dims
    }

    pub fn duplicate(&self) -> Self {
        Self {
            params: self.params.duplicate(),
            dims: self.dims.clone(),
        }
    }
}

/// A stacked network's forward pass: `leaves` alternate layer weights `[K, in, out]` and biases
/// `[K, 1, out]` (a [`StackedMlp`]'s, or a slice of them, see [`members`]), `x[K, B, in]` ->
/// `[K, B, out]`, one `baddbmm` per layer, ReLU between layers.
pub fn stacked_forward(leaves: &[Tensor], x: &Tensor) -> Tensor {
    let layers = leaves.len() / 2;
    let mut h = x.shallow_clone();
    for i in 0..layers {
        h = leaves[2 * i + 1].baddbmm(&h, &leaves[2 * i], 1, 1);
        if i + 1 < layers {
            h = h.relu();
        }
    }
    h
}

/// Members `first .. first + n` of stacked leaves (views along the leading axis).
pub fn members(leaves: &[Tensor], first: i64, n: i64) -> Vec<Tensor> {
    leaves.iter().map(|l| l.narrow(0, first, n)).collect()
}

/// A tensor's values as a host `Vec<f32>`, in row-major order.
pub fn to_vec(t: &Tensor) -> Vec<f32> {
    let t = t
        .detach()
        .to_device(Device::Cpu)
        .to_kind(Kind::Float)
        .contiguous()
        .view(-1);
    Vec::<f32>::try_from(&t).expect("a float tensor converts to Vec<f32>")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gradient_lands_in_the_flat_buffer_in_layout_order() {
        let mut rng = rng(1, 0);
        let mut mlp = Mlp::new(&[3, 4, 2], false, &mut rng, Device::Cpu);
        let x = Tensor::from_slice(&[0.5f32, -1.0, 2.0]).view([1, 3]);
        let loss = mlp.forward(&x).sum(Kind::Float);
        let leaves: Vec<Tensor> = mlp
            .params
            .leaves()
            .iter()
            .map(|l| l.shallow_clone())
            .collect();
        let expected = Tensor::run_backward(&[&loss], &leaves, true, false);
        let expected = Tensor::cat(&expected.iter().map(|g| g.view(-1)).collect::<Vec<_>>(), 0);
        let len = mlp.params.len();
        let got = mlp.params.gradient(&loss);
        assert_eq!(got.size(), [len]);
        assert!(got.allclose(&expected, 0.0, 0.0, false));
    }

    #[test]
    fn adam_matches_hand_computed_first_steps() {
        let mut rng = rng(2, 0);
        let mut p = Params::uniform(&[(vec![2], 0.5)], &mut rng, Device::Cpu);
        let start = to_vec(p.flat());
        let mut adam = Adam::new(&p, 0.1);
        // Step 1: m^ = g and v^ = g^2, so each value moves by lr against its gradient's sign.
        p.grad.copy_(&Tensor::from_slice(&[1.0f32, -2.0]));
        adam.step(&mut p);
        let after_one = to_vec(p.flat());
        assert!(
            (after_one[0] - (start[0] - 0.1)).abs() < 1e-6
                && (after_one[1] - (start[1] + 0.1)).abs() < 1e-6
        );
        // Step 2 by hand for value 0 (g = 1 then 0.5): m = 0.14, v = 0.001249.
        p.grad.copy_(&Tensor::from_slice(&[0.5f32, 3.0]));
        adam.step(&mut p);
        let (m_hat, v_hat) = (0.14 / (1.0 - 0.81), 0.001_249 / (1.0 - 0.998_001));
        let expected = after_one[0] as f64 - 0.1 * m_hat / (f64::sqrt(v_hat) + 1e-8);
        assert!((to_vec(p.flat())[0] as f64 - expected).abs() < 1e-6);
    }

    #[test]
    fn scalar_adam_first_step_is_lr_times_sign() {
        let mut adam = ScalarAdam::new(0.01);
        let x = adam.step(1.0, 123.0);
        assert!((x - 0.99).abs() < 1e-9, "{x}");
    }

    #[test]
    fn polyak_moves_target_by_tau() {
        let mut rng = rng(3, 0);
        let online = Params::uniform(&[(vec![4], 1.0)], &mut rng, Device::Cpu);
        let mut target = Params::uniform(&[(vec![4], 1.0)], &mut rng, Device::Cpu);
        let (a, b) = (to_vec(online.flat()), to_vec(target.flat()));
        target.polyak_towards(&online, 0.25);
        for (i, t) in to_vec(target.flat()).iter().enumerate() {
            assert!((t - (0.75 * b[i] + 0.25 * a[i])).abs() < 1e-6);
        }
    }

    #[test]
    fn stacked_members_compute_what_separate_mlps_would() {
        let dims = [3, 5, 1];
        let stacked = StackedMlp::new(2, &dims, &mut rng(4, 0), Device::Cpu);
        let mut same_draws = rng(4, 0);
        let separate: Vec<Mlp> = (0..2)
            .map(|_| Mlp::new(&dims, false, &mut same_draws, Device::Cpu))
            .collect();
        let x = Tensor::from_slice(&[0.1f32, 0.2, -0.3, 1.0, 0.0, -1.0]).view([2, 3]);
        let out = stacked.forward(&x.unsqueeze(0).expand([2, 2, 3], false));
        for (k, mlp) in separate.iter().enumerate() {
            assert!(
                out.get(k as i64)
                    .allclose(&mlp.forward(&x), 1e-6, 1e-6, false)
            );
        }
    }
}
