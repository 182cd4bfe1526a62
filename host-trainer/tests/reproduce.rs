//! Committed results re-run bit for bit: each folder under `tests/fixtures/reproduce/` holds the
//! `config.toml` and `metrics.csv` of a short run, and training that config again must give the
//! same rows (every column but the wall-clock `steps_per_s`). A change that alters a run's numbers
//! fails here first, which is the signal to re-run the committed results it affects
//! (`scripts/evidence.sh`); re-record these fixtures with `BEX_RECORD=1 cargo test --test reproduce`
//! only then. Runs use one torch thread, as the evidence campaign does.
mod common;

use std::path::{Path, PathBuf};

use bex::config::Config;
use bex::run::RunDir;
use bex::train::{Options, Outcome, Progress, train};
use tch::Device;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/reproduce")
}

fn rerun(fixture: &Path) {
    tch::set_num_threads(1);
    let text = std::fs::read_to_string(fixture.join("config.toml")).unwrap();
    // A committed config.toml may predate keys added since: they take their defaults, which must
    // keep the old behaviour.
    let config = Config::default().merge_toml(&text, "config.toml").unwrap();
    let dir = std::env::temp_dir().join(format!(
        "bex-reproduce-{}-{}",
        std::process::id(),
        fixture.file_name().unwrap().to_string_lossy()
    ));
    let _ = std::fs::remove_dir_all(&dir);
    let run = RunDir::create(&dir, &config).unwrap();
    let options = Options {
        device: Device::Cpu,
        progress: Progress::Silent,
        stop_after: None,
    };
    assert!(matches!(
        train(&run, &options).unwrap(),
        Outcome::Finished { .. }
    ));
    if std::env::var_os("BEX_RECORD").is_some() {
        std::fs::copy(dir.join("metrics.csv"), fixture.join("metrics.csv")).unwrap();
    }
    let expected = common::curve(fixture);
    let got = common::curve(&dir);
    assert_eq!(got.len(), expected.len(), "{}", fixture.display());
    for (g, e) in got.iter().zip(&expected) {
        assert_eq!(
            g,
            e,
            "{}: the row at step {} differs from the committed one",
            fixture.display(),
            e.step
        );
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn committed_short_runs_rerun_bit_for_bit() {
    let mut found = 0;
    let mut dirs: Vec<_> = std::fs::read_dir(fixtures())
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.join("config.toml").is_file())
        .collect();
    dirs.sort();
    for dir in dirs {
        rerun(&dir);
        found += 1;
    }
    assert!(found >= 2, "expected the committed fixtures, found {found}");
}
