//! Which part of the int8 ensemble costs the bounded selection its faithfulness?
//!
//! `cargo run --release -p host-trainer --example selection_attribution -- RUN [N]`
//!
//! A study, not part of the exporter: it puts one part of a trained run's float ensemble at a
//! time on the grid `bex export` gives it, keeps everything else in f32, and measures how far the
//! rule's executed candidate moves: the **overlap** of the executed candidate's exact
//! distributions (`export::executed_distribution`), float `u` against the emulated `u` on the
//! same `N` candidates of the float actor (the ceiling of the same-candidate rate), and the
//! median Spearman correlation of the two `u`, over 256 held-out replay states (every fifth row)
//! under the run's own selection rule. The grids, in the exporter's folded units (each weight
//! times its input's step):
//! - inputs: z-scored states over `max(1.25 max|z|, 1)` and actions over `[-1, 1]`, both
//!   `ENSEMBLE_INPUT_BITS` wide;
//! - activations: `ENSEMBLE_ACTIVATION_BITS` wide per channel over `[0, max]`;
//! - the first layer's action columns: in units `2^-s` of the row's `max |w| / 127`, the
//!   largest shift `s` at which they fit int8 (format 5) or halfwords (format 6) and the row's
//!   worst case stays under the reader's bound (`weights::MAX_WIDE_DOT`); the state columns are
//!   left in f32 (the exporter's state residual makes them 16-bit);
//! - the layers past the first and the head: halfword rows, each on the finest step at which
//!   `sum |w_q| 2^(B - 1)` stays under 7/8 of the bound.
//!
//! Rounding is to nearest (the exporter's GPTQ does better), so the rows are an emulation; the
//! "all" rows are the check against the real files' overlap (`bex export` prints it).
use bex_core::export::{
    FloatEnsemble, FloatMlp, INPUT_HEADROOM, executed_distribution, spearman_rho,
};
use bex_core::weights::{ENSEMBLE_ACTIVATION_BITS, ENSEMBLE_INPUT_BITS, MAX_WIDE_DOT};
use bex_core::{Rng, SelectionParams, squashed_log_density, squashed_sample};
use std::process::ExitCode;

const HELD_OUT: usize = 256;
const CALIBRATION: usize = 2000;
/// The exporter's share of the reader's bound a halfword row may fill (`quantize::ROW_BUDGET`).
const ROW_BUDGET: f64 = 0.875;

/// Which parts go on the exporter's grid; `action_bits` the first layer's action columns'
/// width (8: the file's int8, 16: halfword under the same bound).
#[derive(Clone, Copy, Default)]
struct Grid {
    action_bits: Option<u8>,
    rows: bool,
    activations: bool,
    inputs: bool,
}

/// What the emulation needs of a run: its networks, rows and rule.
struct Study {
    parts: bex::export::Parts,
    d: usize,
    a: usize,
    /// Per input: its step (folded into the first layer's columns).
    input_steps: Vec<f64>,
    /// `[member][layer][channel]` largest activation over the calibration rows.
    act_max: Vec<Vec<Vec<f32>>>,
}

impl Study {
    fn ensemble(&self) -> &bex::world_model::ExportedEnsemble {
        self.parts.ensemble.as_ref().expect("checked in main")
    }

    fn normalised(&self, s: &[f32], action: &[f32]) -> Vec<f32> {
        let e = self.ensemble();
        let z = s.iter().zip(&e.obs_mean).zip(&e.obs_std);
        z.map(|((x, m), sd)| (x - m) / sd)
            .chain(action.iter().copied())
            .collect()
    }

    /// A policy sample at `s` (its candidates' distribution).
    fn sample(&self, s: &[f32], rng: &mut Rng) -> (Vec<f32>, f32) {
        let (mu, log_std) = self.parts.actor.forward(s);
        let sigma: Vec<f32> = log_std.iter().map(|l| l.exp()).collect();
        let eps: Vec<f32> = (0..self.a).map(|_| rng.normal()).collect();
        let mut action = vec![0.0; self.a];
        squashed_sample(&mu, &sigma, &eps, &mut action);
        let log_pi = squashed_log_density(&sigma, &eps, &action);
        (action, log_pi)
    }

    fn new(parts: bex::export::Parts) -> Self {
        let e = parts.ensemble.as_ref().expect("checked in main");
        let d = parts.actor.obs_dim();
        let a = e.ensemble.members[0].layers[0].in_dim - d;
        let mut study = Self {
            parts,
            d,
            a,
            input_steps: Vec::new(),
            act_max: Vec::new(),
        };
        let rows: Vec<Vec<f32>> = study
            .parts
            .states
            .chunks_exact(d)
            .map(<[f32]>::to_vec)
            .collect();
        let every = (rows.len() / CALIBRATION).max(1);
        let mut rng = Rng::new(7);
        let (mut max_z, mut inputs) = (vec![0.0f32; d], Vec::new());
        for s in rows.iter().skip(2).step_by(every) {
            for _ in 0..3 {
                let (action, _) = study.sample(s, &mut rng);
                let x = study.normalised(s, &action);
                max_z
                    .iter_mut()
                    .zip(&x)
                    .for_each(|(m, z)| *m = m.max(z.abs()));
                inputs.push(x);
            }
        }
        let step = 1.0 / f64::from((1u32 << (ENSEMBLE_INPUT_BITS - 1)) - 1);
        study.input_steps = max_z
            .iter()
            .map(|&m| f64::from((m * INPUT_HEADROOM).max(1.0)) * step)
            .chain(std::iter::repeat_n(step, a))
            .collect();
        let members = &study.ensemble().ensemble.members;
        let mut act_max: Vec<Vec<Vec<f32>>> = members
            .iter()
            .map(|m| {
                m.layers[..m.layers.len() - 1]
                    .iter()
                    .map(|l| vec![0.0; l.out_dim])
                    .collect()
            })
            .collect();
        for x in &inputs {
            for (member, maxes) in members.iter().zip(&mut act_max) {
                for (h, max) in member.forward_trace(x).iter().zip(maxes.iter_mut()) {
                    max.iter_mut().zip(h).for_each(|(m, v)| *m = m.max(*v));
                }
            }
        }
        study.act_max = act_max;
        study
    }

    /// Each input's step in layer `l` of `member`.
    fn steps(&self, member: usize, l: usize) -> Vec<f64> {
        if l == 0 {
            return self.input_steps.clone();
        }
        let top = f64::from((1u32 << ENSEMBLE_ACTIVATION_BITS) - 1);
        self.act_max[member][l - 1]
            .iter()
            .map(|&m| f64::from(m.max(1e-6)) / top)
            .collect()
    }

    /// The float ensemble with `grid`'s weights rounded.
    fn rounded(&self, grid: Grid) -> FloatEnsemble {
        let mut ensemble = self.ensemble().ensemble.clone();
        let x_max = f64::from(1u32 << (ENSEMBLE_INPUT_BITS - 1));
        let bound = MAX_WIDE_DOT as f64;
        for (member, m) in ensemble.members.iter_mut().enumerate() {
            for (l, layer) in m.layers.iter_mut().enumerate() {
                let steps = self.steps(member, l);
                let in_dim = layer.in_dim;
                for (row, bias) in layer.weights.chunks_exact_mut(in_dim).zip(&layer.bias) {
                    let folded: Vec<f64> = row
                        .iter()
                        .zip(&steps)
                        .map(|(w, s)| f64::from(*w) * s)
                        .collect();
                    let step = match (l, grid.action_bits) {
                        (0, Some(bits)) => {
                            let max = folded.iter().fold(0.0f64, |m, w| m.max(w.abs()));
                            let max_action =
                                folded[self.d..].iter().fold(0.0f64, |m, w| m.max(w.abs()));
                            if max_action == 0.0 {
                                continue;
                            }
                            let unit = max / 127.0;
                            let top = f64::from((1u32 << (bits - 1)) - 1);
                            let sum =
                                |w: &[f64]| w.iter().map(|w| w.abs()).sum::<f64>() / unit * x_max;
                            let pre = sum(&folded[..self.d]) + f64::from(bias.abs()) / unit;
                            let worst =
                                |s: u32| f64::from(1u32 << s) * (pre + sum(&folded[self.d..]));
                            let mut s = 0u32;
                            while s < 15
                                && max_action / (unit / f64::from(1u32 << (s + 1))) <= top
                                && worst(s + 1) < bound
                            {
                                s += 1;
                            }
                            unit / f64::from(1u32 << s)
                        }
                        (0, None) => continue,
                        (_, _) if grid.rows => {
                            let half = f64::from(1u32 << (ENSEMBLE_ACTIVATION_BITS - 1));
                            let sum: f64 = folded.iter().map(|w| w.abs()).sum();
                            let max = folded.iter().fold(0.0f64, |m, w| m.max(w.abs()));
                            (sum * half / (ROW_BUDGET * bound)).max(max / 32767.0)
                        }
                        _ => continue,
                    };
                    let first = if l == 0 { self.d } else { 0 };
                    for ((w, f), s) in row.iter_mut().zip(&folded).zip(&steps).skip(first) {
                        *w = (((f / step).round() * step) / s) as f32;
                    }
                }
            }
        }
        ensemble
    }

    /// One member's output on `x`, its inputs and activations on `grid`'s grids.
    fn forward(&self, net: &FloatMlp, member: usize, x: &[f32], grid: Grid) -> Vec<f32> {
        let mut h = x.to_vec();
        if grid.inputs {
            let top = f64::from((1u32 << (ENSEMBLE_INPUT_BITS - 1)) - 1);
            for (v, s) in h.iter_mut().zip(&self.input_steps) {
                *v = ((f64::from(*v) / s).round().clamp(-top, top) * s) as f32;
            }
        }
        let last = net.layers.len() - 1;
        for (l, layer) in net.layers.iter().enumerate() {
            let mut out = layer.forward(&h);
            if l < last {
                let top = f64::from((1u32 << ENSEMBLE_ACTIVATION_BITS) - 1);
                for (v, max) in out.iter_mut().zip(&self.act_max[member][l]) {
                    *v = v.max(0.0);
                    if grid.activations {
                        let s = f64::from(max.max(1e-6)) / top;
                        *v = ((f64::from(*v) / s).round().min(top) * s) as f32;
                    }
                }
            }
            h = out;
        }
        h
    }

    fn uncertainty(
        &self,
        ensemble: &FloatEnsemble,
        grid: Grid,
        s: &[f32],
        candidates: &[f32],
    ) -> Vec<f32> {
        let (d, n, m) = (self.d, candidates.len() / self.a, ensemble.members.len());
        let mut predictions = vec![0.0f32; m * n * d];
        for (c, candidate) in candidates.chunks_exact(self.a).enumerate() {
            let x = self.normalised(s, candidate);
            for (k, net) in ensemble.members.iter().enumerate() {
                let out = self.forward(net, k, &x, grid);
                predictions[(k * n + c) * d..][..d].copy_from_slice(&out[..d]);
            }
        }
        let mut u = vec![0.0; n];
        bex_core::select::uncertainty(&predictions, m, n, d, &mut u).expect("finite predictions");
        u
    }

    /// Mean overlap and median Spearman of `grid` against f32 on the held-out states.
    fn measure(&self, params: &SelectionParams, grid: Grid) -> (f64, f32) {
        let n = usize::from(params.candidates);
        let emulated = self.rounded(grid);
        let float = &self.ensemble().ensemble;
        let mut rng = Rng::new(11);
        let (mut overlap, mut rho) = (0.0f64, Vec::new());
        let held: Vec<&[f32]> = self
            .parts
            .states
            .chunks_exact(self.d)
            .step_by(5)
            .take(HELD_OUT)
            .collect();
        for s in &held {
            let (mut candidates, mut log_pi) = (Vec::new(), Vec::new());
            for _ in 0..n {
                let (action, lp) = self.sample(s, &mut rng);
                candidates.extend(action);
                log_pi.push(lp);
            }
            let mean: Vec<f32> = self
                .parts
                .actor
                .forward(s)
                .0
                .iter()
                .map(|x| x.tanh())
                .collect();
            let u_float = self.uncertainty(float, Grid::default(), s, &candidates);
            let u_grid = self.uncertainty(&emulated, grid, s, &candidates);
            let a = self.a;
            let p = executed_distribution(params, &candidates, a, &mean, &u_float, &log_pi);
            let q = executed_distribution(params, &candidates, a, &mean, &u_grid, &log_pi);
            let (p, q) = (p.expect("valid rule"), q.expect("valid rule"));
            overlap += p
                .iter()
                .zip(&q)
                .map(|(p, q)| f64::from(p.min(*q)))
                .sum::<f64>();
            rho.push(spearman_rho(&u_grid, &u_float));
        }
        rho.sort_by(f32::total_cmp);
        (overlap / held.len() as f64, rho[rho.len() / 2])
    }
}

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().collect();
    let Some(run) = args.get(1) else {
        eprintln!("usage: selection_attribution RUN [N]");
        return ExitCode::from(2);
    };
    let parts = match bex::export::parts_from_run(std::path::Path::new(run), None, false) {
        Ok(parts) if parts.ensemble.is_some() => parts,
        Ok(_) => {
            eprintln!("selection_attribution: {run} has no world model");
            return ExitCode::FAILURE;
        }
        Err(e) => {
            eprintln!("selection_attribution: {e}");
            return ExitCode::FAILURE;
        }
    };
    let mut params = parts.selection;
    match args.get(2).map(|n| n.parse::<u16>()) {
        None => params.candidates = 32,
        Some(Ok(n)) if n > 0 => params.candidates = n,
        Some(_) => {
            eprintln!("selection_attribution: N must be a positive integer");
            return ExitCode::from(2);
        }
    }
    let study = Study::new(parts);
    println!(
        "{run}: N = {}, T = {}, {:?}, S = {}, {:?} rule; {HELD_OUT} held-out states",
        params.candidates, params.temperature, params.normalisation, params.draws, params.rule
    );
    println!("| on the exporter's grid | overlap | Spearman u (median) |");
    println!("|---|---:|---:|");
    let all = Grid {
        action_bits: Some(8),
        rows: true,
        activations: true,
        inputs: true,
    };
    let rows = [
        ("none (f32)", Grid::default()),
        (
            "inputs, 14-bit",
            Grid {
                inputs: true,
                ..Grid::default()
            },
        ),
        (
            "activations, 15-bit",
            Grid {
                activations: true,
                ..Grid::default()
            },
        ),
        (
            "first layer's action columns, int8 (format 5)",
            Grid {
                action_bits: Some(8),
                ..Grid::default()
            },
        ),
        (
            "first layer's action columns, halfword (format 6)",
            Grid {
                action_bits: Some(16),
                ..Grid::default()
            },
        ),
        (
            "layers past the first and head, bounded rows",
            Grid {
                rows: true,
                ..Grid::default()
            },
        ),
        ("all, format 5", all),
        (
            "all, format 6 (the exporter's file)",
            Grid {
                action_bits: Some(16),
                ..all
            },
        ),
    ];
    for (name, grid) in rows {
        let (overlap, rho) = study.measure(&params, grid);
        println!("| {name} | {:.1} % | {rho:.3} |", 100.0 * overlap);
    }
    ExitCode::SUCCESS
}
