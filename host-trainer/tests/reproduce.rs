//! Committed results re-run bit for bit: each folder under `tests/fixtures/reproduce/` holds the
//! `config.toml` of a short run and, per numerics class of machine (`bex::machine`: the CPU's
//! vendor and vector instruction set, which libtorch's kernels round by), the `metrics.csv` it
//! gives there, `metrics-<class>.csv`. Training that config again must give the same rows (every
//! column but the wall-clock `steps_per_s`) as this machine's class's file. A change that alters a
//! run's numbers fails here first, which is the signal to re-run the committed results it affects
//! (`scripts/evidence.sh`); re-record these fixtures with `BEX_RECORD=1 cargo test --test
//! reproduce` only then, on a machine of each class. On a class with no committed curve the test
//! trains the config twice and checks that both runs agree (a run is a function of its config
//! here), and says that the cross-session check needs a recording. Runs use one torch thread, as
//! the evidence campaign does.
mod common;

use std::path::{Path, PathBuf};

use bex::config::Config;
use bex::machine::{Machine, Provenance};
use bex::metrics::Row;
use bex::run::RunDir;
use bex::train::{Options, Outcome, Progress, train};
use tch::Device;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/reproduce")
}

/// Trains `fixture`'s config in a fresh temporary run (`tag` tells two runs apart); its rows and
/// its `metrics.csv` as written.
fn train_fixture(fixture: &Path, tag: &str) -> (Vec<Row>, Vec<u8>) {
    let text = std::fs::read_to_string(fixture.join("config.toml")).unwrap();
    // A committed config.toml may predate keys added since: they take their defaults, which must
    // keep the old behaviour.
    let config = Config::default().merge_toml(&text, "config.toml").unwrap();
    let dir = std::env::temp_dir().join(format!(
        "bex-reproduce-{}-{}-{tag}",
        std::process::id(),
        fixture.file_name().unwrap().to_string_lossy()
    ));
    let _ = std::fs::remove_dir_all(&dir);
    let run = RunDir::create(&dir, &config).unwrap();
    let options = Options::new(Device::Cpu, Progress::Silent, None);
    assert!(matches!(
        train(&run, &options).unwrap(),
        Outcome::Finished { .. }
    ));
    // The run says where it was trained: one segment, from step 0, of this machine.
    let provenance = Provenance::read(&dir.join("machine.toml")).unwrap();
    assert_eq!(provenance.segments.len(), 1, "{provenance:?}");
    assert_eq!(provenance.segments[0].from_step, 0);
    assert_eq!(provenance.segments[0].machine, Machine::here(Device::Cpu));
    let rows = common::curve(&dir);
    let file = std::fs::read(dir.join("metrics.csv")).unwrap();
    std::fs::remove_dir_all(&dir).unwrap();
    (rows, file)
}

fn assert_same(got: &[Row], expected: &[Row], what: &str) {
    assert_eq!(got.len(), expected.len(), "{what}");
    for (g, e) in got.iter().zip(expected) {
        assert_eq!(g, e, "{what}: the row at step {} differs", e.step);
    }
}

/// Re-runs `fixture` against the curve committed for `class`; returns whether there was one.
fn rerun(fixture: &Path, class: &str) -> bool {
    let committed = fixture.join(format!("metrics-{class}.csv"));
    let (got, file) = train_fixture(fixture, "a");
    if std::env::var_os("BEX_RECORD").is_some() {
        std::fs::write(&committed, file).unwrap();
    }
    if committed.is_file() {
        let what = format!("{} (class {class})", committed.display());
        assert_same(&got, &common::rows(&committed), &what);
        return true;
    }
    let (again, _) = train_fixture(fixture, "b");
    assert_same(
        &again,
        &got,
        &format!("{}: two runs here", fixture.display()),
    );
    false
}

#[test]
fn committed_short_runs_rerun_bit_for_bit() {
    tch::set_num_threads(1);
    let class = Machine::here(Device::Cpu).class();
    let mut dirs: Vec<_> = std::fs::read_dir(fixtures())
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.join("config.toml").is_file())
        .collect();
    dirs.sort();
    assert!(
        dirs.len() >= 2,
        "expected the committed fixtures, found {}",
        dirs.len()
    );
    let mut recorded = 0;
    for dir in &dirs {
        // Every fixture has a curve of at least one class, so the files are not lost unnoticed.
        let curves = std::fs::read_dir(dir)
            .unwrap()
            .filter(|e| {
                let name = e.as_ref().unwrap().file_name();
                let name = name.to_string_lossy();
                name.starts_with("metrics-") && name.ends_with(".csv")
            })
            .count();
        assert!(
            curves >= 1,
            "{}: no committed metrics-<class>.csv",
            dir.display()
        );
        recorded += usize::from(rerun(dir, &class));
    }
    if recorded == 0 {
        eprintln!(
            "reproduce: no committed curve for this machine's class {class}: checked only that two \
             runs here agree; record its curves with BEX_RECORD=1 cargo test --test reproduce"
        );
    }
}
