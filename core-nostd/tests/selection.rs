//! The selection rule's statistics match its definition (DESIGN.md, "Bounded exploration").

use bex_core::select::{authors, bounded, gibbs, uncertainty};
use bex_core::{Normalisation, Rng, Sampler, SelectionParams, SelectionRule};

/// Pearson's chi-square statistic of `counts` against `probs` over `trials` draws.
fn chi_square(counts: &[u32], probs: &[f32], trials: u32) -> f64 {
    counts
        .iter()
        .zip(probs)
        .map(|(&c, &p)| {
            let expected = f64::from(p) * f64::from(trials);
            (f64::from(c) - expected).powi(2) / expected
        })
        .sum()
}

/// 99.9th percentile of chi-square with 4 degrees of freedom: a correct sampler fails 1 in 1000.
const CHI2_4_999: f64 = 18.47;

const UNCERTAINTY: [f32; 5] = [0.3, 1.7, 0.9, 2.4, 1.1];

#[test]
fn one_draw_follows_the_gibbs_probabilities_under_every_normalisation() {
    // Candidates in 1-D, all different, so the executed index identifies the draw.
    let candidates = [-0.8, -0.4, 0.0, 0.4, 0.8];
    for (norm, temperature) in [
        (Normalisation::MinMax, 1.0),
        (Normalisation::ZScore, 0.7),
        (Normalisation::None, 2.0),
    ] {
        let mut probs = [0.0; 5];
        gibbs(&UNCERTAINTY, temperature, norm, &mut probs).unwrap();
        let params = SelectionParams {
            candidates: 5,
            draws: 1,
            temperature,
            normalisation: norm,
            ..SelectionParams::default()
        };
        let mut rng = Rng::new(21);
        let mut scratch = [0.0; 5];
        let mut counts = [0u32; 5];
        let trials = 50_000;
        for _ in 0..trials {
            let i = bounded(
                &candidates,
                1,
                &[0.0],
                &UNCERTAINTY,
                &params,
                &mut rng,
                &mut scratch,
            )
            .unwrap();
            counts[i] += 1;
        }
        let chi2 = chi_square(&counts, &probs, trials);
        assert!(
            chi2 < CHI2_4_999,
            "{norm:?}: chi2 = {chi2:.2}, counts {counts:?}, probs {probs:?}"
        );
    }
}

#[test]
fn gibbs_matches_its_formula_for_each_normalisation() {
    let u = UNCERTAINTY;
    let softmax = |x: [f64; 5]| {
        let max = x.iter().copied().fold(f64::MIN, f64::max);
        let z: f64 = x.iter().map(|v| (v - max).exp()).sum();
        x.map(|v| (v - max).exp() / z)
    };
    let (lo, hi) = (0.3f64, 2.4f64);
    let mean = u.iter().map(|&v| f64::from(v)).sum::<f64>() / 5.0;
    let std = (u
        .iter()
        .map(|&v| (f64::from(v) - mean).powi(2))
        .sum::<f64>()
        / 5.0)
        .sqrt();
    let cases = [
        (
            Normalisation::MinMax,
            u.map(|v| (f64::from(v) - lo) / (hi - lo)),
        ),
        (
            Normalisation::ZScore,
            u.map(|v| (f64::from(v) - mean) / std),
        ),
        (Normalisation::None, u.map(f64::from)),
    ];
    for (norm, normalised) in cases {
        let want = softmax(normalised.map(|v| v / 0.5));
        let mut got = [0.0; 5];
        gibbs(&u, 0.5, norm, &mut got).unwrap();
        for (g, w) in got.iter().zip(want) {
            assert!(
                (f64::from(*g) - w).abs() < 1e-5,
                "{norm:?}: {got:?} vs {want:?}"
            );
        }
    }
}

#[test]
fn large_s_converges_to_the_candidate_closest_to_the_mean() {
    // 2-D candidates; candidate 2 is closest to the mean but the least uncertain.
    let candidates = [0.9, 0.9, -0.7, 0.2, 0.12, 0.08, -0.5, -0.9, 0.6, -0.2];
    let mean = [0.1, 0.1];
    let u = [5.0, 4.0, 0.0, 3.0, 2.0];
    let params = SelectionParams {
        candidates: 5,
        draws: 200,
        ..SelectionParams::default()
    };
    let mut rng = Rng::new(22);
    let mut scratch = [0.0; 5];
    for _ in 0..1000 {
        assert_eq!(
            bounded(&candidates, 2, &mean, &u, &params, &mut rng, &mut scratch).unwrap(),
            2
        );
    }
}

#[test]
fn more_draws_move_the_choice_towards_the_mean() {
    let candidates: Vec<f32> = (0..16).map(|i| -1.0 + i as f32 / 7.5).collect();
    let u: Vec<f32> = candidates.iter().map(|c| c.abs()).collect(); // far = uncertain
    let mut rng = Rng::new(23);
    let mut scratch = [0.0; 16];
    let mut mean_distance = |draws| {
        let params = SelectionParams {
            candidates: 16,
            draws,
            ..SelectionParams::default()
        };
        (0..5000)
            .map(|_| {
                candidates
                    [bounded(&candidates, 1, &[0.0], &u, &params, &mut rng, &mut scratch).unwrap()]
                .abs()
            })
            .sum::<f32>()
            / 5000.0
    };
    let (d1, d5, d50) = (mean_distance(1), mean_distance(5), mean_distance(50));
    assert!(d1 > d5 && d5 > d50, "distances {d1} {d5} {d50}");
}

#[test]
fn authors_rule_follows_its_mixed_softmax() {
    let log_pi = [-1.0f32, 0.5, -0.2, 0.0, -2.0];
    let mix = 0.3f32;
    let softmax = |x: &[f32]| {
        let max = x.iter().copied().fold(f32::MIN, f32::max);
        let z: f32 = x.iter().map(|v| (v - max).exp()).sum();
        x.iter().map(|v| (v - max).exp() / z).collect::<Vec<_>>()
    };
    let (p_pi, p_u) = (softmax(&log_pi), softmax(&UNCERTAINTY));
    let mixed: Vec<f32> = p_pi
        .iter()
        .zip(&p_u)
        .map(|(a, b)| (1.0 - mix) * a + mix * b)
        .collect();
    let probs = softmax(&mixed);
    let mut rng = Rng::new(24);
    let mut scratch = [0.0; 5];
    let mut counts = [0u32; 5];
    let trials = 50_000;
    for _ in 0..trials {
        counts[authors(
            &log_pi,
            &UNCERTAINTY,
            mix,
            Sampler::InverseCdf,
            &mut rng,
            &mut scratch,
        )
        .unwrap()] += 1;
    }
    let chi2 = chi_square(&counts, &probs, trials);
    assert!(
        chi2 < CHI2_4_999,
        "chi2 = {chi2:.2}, counts {counts:?}, probs {probs:?}"
    );
}

#[test]
fn uncertainty_layout_is_member_major_then_candidate_then_dim() {
    // M = 3, N = 2, D = 2: candidate 0 agrees across members, candidate 1 does not in dim 1.
    let predictions = [
        0.5, 1.0, 0.5, 0.0, // member 0: candidate 0, candidate 1
        0.5, 1.0, 0.5, 3.0, // member 1
        0.5, 1.0, 0.5, 6.0, // member 2
    ];
    let mut out = [0.0; 2];
    uncertainty(&predictions, 3, 2, 2, &mut out).unwrap();
    assert_eq!(out[0], 0.0);
    assert!((out[1] - 6.0).abs() < 1e-6, "{out:?}"); // population variance of (0, 3, 6)
}

#[test]
fn default_selection_is_the_papers() {
    let p = SelectionParams::default();
    assert_eq!((p.candidates, p.draws, p.temperature), (100, 5, 1.0));
    assert_eq!(
        (p.normalisation, p.rule),
        (Normalisation::MinMax, SelectionRule::Paper)
    );
}
