//! Golden bytes: a committed weights file and the exact action bits it must give for fixed
//! observations, in both modes, so a change to the writer, the format, the kernels or the
//! selection rule cannot pass unnoticed (as postcard's tests pin their bytes).
//!
//! `tests/fixtures/golden.bexq` is the `Fixture` below built by `export::build`;
//! `tests/fixtures/golden-actions.txt` holds one line per tick, `mode` and the actions' f32 bits
//! in hex. `tests/fixtures/golden-actions-int8.txt` holds the actions of format version 1 (all
//! activations int8), which the same fixture exported with 8-bit ensemble layers must still give:
//! the wide layers changed nothing for the int8 ones. `tests/fixtures/golden-v2.bexq` and
//! `golden-actions-v2.txt` are the last format version 2 file and its actions (committed with
//! version 2, never re-blessed), `golden-v3.bexq` and `golden-actions-v3.txt` the last of
//! version 3, `golden-v4.bexq` and `golden-actions-v4.txt` the last of version 4,
//! `golden-v5.bexq` and `golden-actions-v5.txt` the last of version 5 (an int8 first ensemble
//! layer): this reader must still read them and give those actions. `tests/fixtures/golden-actions-gumbel.txt` pins
//! the same fixture's ticks with the Gumbel-max sampler (`Sampler::Gumbel`, the exporter's
//! default for robots; the fixture itself keeps the inverse CDF, so its file stays comparable
//! with the older versions'). An intended
//! change re-blesses `golden.bexq` and `golden-actions.txt`: `BEX_BLESS=1 cargo test -p bex-core
//! --features std --test golden`, then review and commit the diff with the change that caused
//! it.
#![cfg(feature = "std")]

mod common;

use bex_core::{HostController, Mode, Model, Rng, Sampler, SelectionParams};
use std::fmt::Write as _;
use std::path::PathBuf;

fn fixture() -> common::Fixture {
    fixture_drawing(Sampler::InverseCdf)
}

fn fixture_drawing(sampler: Sampler) -> common::Fixture {
    // Hidden 32-32 (the DSP's fused shapes), A = 3 (the first layer's two-word window), N = 10
    // (a partial last group of four).
    common::Fixture::new(
        2024,
        11,
        3,
        &[32, 32],
        3,
        SelectionParams {
            candidates: 10,
            sampler,
            ..SelectionParams::default()
        },
    )
}

fn path(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

/// Twelve ticks of each mode from one controller (seed 7) on observations from seed 11; with
/// `uncertainty`, each bounded tick's line also holds its candidates' `u` bits after a `u`, so
/// the ensemble's arithmetic is pinned even where it does not change the chosen candidate.
fn ticks(bytes: &[u8], uncertainty: bool) -> String {
    let fixture = fixture();
    let model = Model::from_bytes(bytes).expect("the golden file reads");
    let mut controller = Box::new(HostController::new(model, 7).unwrap());
    let mut rng = Rng::new(11);
    let mut out = String::new();
    for mode in [Mode::Mean, Mode::Bounded] {
        for _ in 0..12 {
            let obs = fixture.observation(&mut rng);
            let action = controller.act(&obs, mode).unwrap();
            let name = if mode == Mode::Mean {
                "mean"
            } else {
                "bounded"
            };
            write!(out, "{name}").unwrap();
            for a in action {
                write!(out, " {:08x}", a.to_bits()).unwrap();
            }
            if uncertainty && mode == Mode::Bounded {
                out.push_str(" u");
                for u in controller.last_selection().uncertainty {
                    write!(out, " {:08x}", u.to_bits()).unwrap();
                }
            }
            out.push('\n');
        }
    }
    out
}

/// The ticks' actions (the format of the version 1 and 2 action files).
fn actions(bytes: &[u8]) -> String {
    ticks(bytes, false)
}

#[test]
fn golden_file_and_its_actions_are_unchanged() {
    let built = fixture().bytes();
    let computed = ticks(&built, true);
    if std::env::var("BEX_BLESS").is_ok_and(|v| v == "1") {
        std::fs::write(path("golden.bexq"), &built).unwrap();
        std::fs::write(path("golden-actions.txt"), &computed).unwrap();
        eprintln!("BLESSED tests/fixtures/golden.bexq and golden-actions.txt: review the diff");
        return;
    }
    let committed = std::fs::read(path("golden.bexq")).expect("tests/fixtures/golden.bexq");
    let expected = std::fs::read_to_string(path("golden-actions.txt")).expect("golden-actions.txt");
    assert!(
        built == committed,
        "export::build no longer writes the committed golden.bexq ({} vs {} bytes): a format or \
         quantiser change; re-bless with BEX_BLESS=1 if intended",
        built.len(),
        committed.len()
    );
    let from_file = ticks(&committed, true);
    for (i, (got, want)) in from_file.lines().zip(expected.lines()).enumerate() {
        assert_eq!(got, want, "tick {i}: the committed file's actions changed");
    }
    assert_eq!(from_file.lines().count(), expected.lines().count());
}

/// The fixture drawing by the Gumbel-max race: the same file but for its sampler, so its mean
/// ticks are the golden ones and its bounded ticks pin the race (blessed with the golden file).
#[test]
fn the_gumbel_sampler_gives_its_committed_actions() {
    let built = fixture_drawing(Sampler::Gumbel).bytes();
    let computed = ticks(&built, true);
    let file = path("golden-actions-gumbel.txt");
    if std::env::var("BEX_BLESS").is_ok_and(|v| v == "1") {
        std::fs::write(&file, &computed).unwrap();
        eprintln!("BLESSED tests/fixtures/golden-actions-gumbel.txt: review the diff");
        return;
    }
    let expected = std::fs::read_to_string(&file).expect("golden-actions-gumbel.txt");
    let golden = std::fs::read_to_string(path("golden-actions.txt")).expect("golden-actions.txt");
    for (i, (got, want)) in computed.lines().zip(expected.lines()).enumerate() {
        assert_eq!(got, want, "tick {i}: the Gumbel sampler's actions changed");
    }
    assert_eq!(computed.lines().count(), expected.lines().count());
    // Only the draws differ: the mean ticks (first) are the same, and so are the first bounded
    // tick's candidates and u (later ticks' candidates differ: the race takes N uniforms per draw
    // where the inverse CDF takes one, so the generator moves on differently).
    let u = |line: &str| line.split_once(" u ").map(|(_, u)| u.to_string());
    let mean = |text: &str| text.lines().filter(|l| l.starts_with("mean")).count();
    assert_eq!(mean(&computed), 12);
    let first_bounded = 12;
    for (gumbel, inverse) in computed.lines().zip(golden.lines()).take(first_bounded + 1) {
        assert_eq!(u(gumbel), u(inverse));
        if gumbel.starts_with("mean") {
            assert_eq!(gumbel, inverse);
        }
    }
    assert_ne!(
        computed, golden,
        "the race draws other candidates than the inverse CDF"
    );
}

/// Format version 2 with every ensemble layer 8 bits wide computes exactly what version 1 did:
/// its actions are version 1's committed ones (not re-blessed; they pin the int8 path).
#[test]
fn int8_ensemble_layers_give_format_version_1s_actions() {
    let spec_owner = fixture();
    let built = bex_core::export::build_with_activation_bits(&spec_owner.spec(), 8)
        .expect("the fixture builds with 8-bit ensemble layers")
        .bytes;
    let expected = std::fs::read_to_string(path("golden-actions-int8.txt")).expect("int8 actions");
    let got = actions(&built);
    for (i, (got, want)) in got.lines().zip(expected.lines()).enumerate() {
        assert_eq!(got, want, "tick {i}: the int8 path's actions changed");
    }
    assert_eq!(got.lines().count(), expected.lines().count());
}

/// The committed file of an older format `version` reads and gives the actions it gave when
/// that version was current.
fn an_old_file_gives_its_actions(version: u16) {
    let old = std::fs::read(path(&format!("golden-v{version}.bexq"))).expect("the old file");
    assert_eq!(
        u16::from_le_bytes([old[4], old[5]]),
        version,
        "a version {version} file"
    );
    let expected = std::fs::read_to_string(path(&format!("golden-actions-v{version}.txt")))
        .expect("its actions");
    // From version 3 on the file pins the bounded ticks' uncertainties too.
    let got = ticks(&old, expected.contains(" u "));
    for (i, (got, want)) in got.lines().zip(expected.lines()).enumerate() {
        assert_eq!(
            got, want,
            "tick {i}: the version {version} file's actions changed"
        );
    }
    assert_eq!(got.lines().count(), expected.lines().count());
}

/// A format version 2 file (int8 weights everywhere, no weight widths in its payload) still
/// reads and gives the actions it gave when version 2 was current.
#[test]
fn a_format_version_2_file_reads_and_gives_its_actions() {
    an_old_file_gives_its_actions(2);
}

/// A format version 3 file (no state residual in its payload) still reads and gives the actions
/// it gave when version 3 was current.
#[test]
fn a_format_version_3_file_reads_and_gives_its_actions() {
    an_old_file_gives_its_actions(3);
}

/// A format version 4 file (no sampler in its payload: it draws by inverse CDF) still reads and
/// gives the actions it gave when version 4 was current.
#[test]
fn a_format_version_4_file_reads_and_gives_its_actions() {
    an_old_file_gives_its_actions(4);
}

/// A format version 5 file (an int8 first ensemble layer, its rows not padded) still reads and
/// gives the actions it gave when version 5 was current.
#[test]
fn a_format_version_5_file_reads_and_gives_its_actions() {
    an_old_file_gives_its_actions(5);
}
