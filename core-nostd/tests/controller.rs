//! The controller firmware (`core-nostd/firmware`, binary `controller`) at `bex export`'s default
//! dims (D = 17, A = 6, actor 256-256, ensemble 5 x 128-128, N = 32): its `.text` fits the
//! 32 KiB code budget, and under QEMU mps2-an386 its actions equal the host's bit for bit.
//!
//! The model is `make_model`'s `hidden=256 model_hidden=128` file (the same random networks and
//! calibration), so `cargo run -p bex-core --features std --example make_model -- m.bexq
//! hidden=256 model_hidden=128` reproduces the firmware measured here. Fails when the
//! thumbv7em target or `qemu-system-arm` is missing, unless `BEX_SKIP_QEMU=1` (then it skips,
//! saying so).
#![cfg(all(feature = "std", unix))]

mod common;

use bex_core::export::{FloatActor, FloatEnsemble, ModelSpec, build};
use bex_core::{HostController, Mode, Model, Rng, SelectionParams};
use std::process::{Command, Stdio};

/// The code budget of a controller firmware: 32 KiB of `.text`.
const TEXT_BUDGET: u64 = 32 * 1024;
/// The firmware's ticks per mode and seeds (`src/bin/controller.rs`).
const TICKS: usize = 9;
const OBS_SEED: u64 = 7;
const CONTROLLER_SEED: u64 = 0;
/// Set to 1 to skip where QEMU or the target cannot be installed (never in CI).
const SKIP_SWITCH: &str = "BEX_SKIP_QEMU";

/// `make_model OUT hidden=256 model_hidden=128` (its other defaults: obs 17, actions 6, two
/// hidden layers, 5 members, 32 candidates, 5 draws, seed 1).
fn default_dims_model() -> Vec<u8> {
    let (obs, actions) = (17, 6);
    let mut rng = Rng::new(1);
    let actor = FloatActor::random(obs, &[256, 256], actions, &mut rng);
    let ensemble = FloatEnsemble::random(5, obs, &[128, 128], actions, &mut rng);
    let calibration: Vec<f32> = (0..512 * obs).map(|_| rng.normal()).collect();
    let (zeros, ones) = (vec![0.0; obs], vec![1.0; obs]);
    let spec = ModelSpec {
        task: "random",
        obs_dim: obs,
        action_dim: actions,
        actor: &actor,
        ensemble: Some(&ensemble),
        obs_mean: &zeros,
        obs_std: &ones,
        delta_mean: &zeros,
        delta_std: &ones,
        action_scale: &[1.0; 6],
        action_bias: &[0.0; 6],
        selection: SelectionParams {
            candidates: 32,
            draws: 5,
            ..SelectionParams::default()
        },
        calibration: &calibration,
    };
    build(&spec).expect("the default-dims model builds").bytes
}

fn skip_or_fail(missing: &str) {
    if std::env::var(SKIP_SWITCH).is_ok_and(|v| v == "1") {
        eprintln!("SKIPPED controller firmware checks because {SKIP_SWITCH}=1: {missing}");
        return;
    }
    panic!("the controller firmware checks {missing}; set {SKIP_SWITCH}=1 to skip them");
}

/// The size of the section `name` of a 32-bit little-endian ELF file (what `llvm-size -A` lists).
fn section_size(elf: &[u8], name: &str) -> Option<u64> {
    let u16_at = |at: usize| Some(u16::from_le_bytes(elf.get(at..at + 2)?.try_into().ok()?));
    let u32_at = |at: usize| Some(u32::from_le_bytes(elf.get(at..at + 4)?.try_into().ok()?));
    if elf.get(..6)? != b"\x7fELF\x01\x01" {
        return None; // not ELF32, little-endian
    }
    let (table, entry) = (u32_at(0x20)? as usize, usize::from(u16_at(0x2E)?));
    let (count, names) = (usize::from(u16_at(0x30)?), usize::from(u16_at(0x32)?));
    let header = |i: usize| table + i * entry;
    let strings = u32_at(header(names) + 16)? as usize;
    (0..count).find_map(|i| {
        let at = strings + u32_at(header(i))? as usize;
        let end = at + elf.get(at..)?.iter().position(|&b| b == 0)?;
        (elf.get(at..end)? == name.as_bytes()).then(|| u32_at(header(i) + 20).map(u64::from))?
    })
}

/// The host's checksums of the firmware's ticks: the same observation stream, controller seed
/// and mode order, FNV-1a over the bits of every action.
fn host_checksums(bytes: &[u8]) -> Vec<String> {
    let model = Model::from_bytes(bytes).unwrap();
    let d = model.obs_dim();
    let mut controller = Box::new(HostController::new(model, CONTROLLER_SEED).unwrap());
    let mut plant = Rng::new(OBS_SEED);
    let mut lines = Vec::new();
    for (mode, name) in [(Mode::Mean, "mean"), (Mode::Bounded, "bounded")] {
        let mut hash = 0x811C_9DC5u32;
        for _ in 0..TICKS {
            let obs: Vec<f32> = (0..d).map(|_| plant.normal()).collect();
            let action = controller.act(&obs, mode).unwrap();
            for byte in action.iter().flat_map(|v| v.to_bits().to_le_bytes()) {
                hash = (hash ^ u32::from(byte)).wrapping_mul(0x0100_0193);
            }
        }
        lines.push(format!("bex-controller mode={name} checksum={hash:#010x}"));
    }
    lines
}

#[test]
fn controller_firmware_fits_32_kib_and_acts_as_the_host_does() {
    if !common::firmware::target_installed() {
        return skip_or_fail(
            "need the thumbv7em-none-eabihf target (`rustup target add thumbv7em-none-eabihf`; scripts/setup.sh does it)",
        );
    }
    let bytes = default_dims_model();
    let work = std::env::temp_dir().join(format!("bex-controller-{}", std::process::id()));
    std::fs::create_dir_all(&work).unwrap();
    let model_path = work.join("default-dims.bexq");
    std::fs::write(&model_path, &bytes).unwrap();
    let elf_path = common::firmware::build("controller", &model_path);

    let elf = std::fs::read(&elf_path).unwrap();
    let text = section_size(&elf, ".text").expect("the firmware has a .text section");
    eprintln!("controller firmware .text: {text} bytes (budget {TEXT_BUDGET})");
    assert!(
        text <= TEXT_BUDGET,
        "the controller firmware's .text is {text} bytes, over the 32 KiB budget ({TEXT_BUDGET} \
         bytes) by {}; core-nostd/README.md, \"Code size\", says how to find what pulled it in",
        text - TEXT_BUDGET
    );

    if !common::firmware::tool_present("qemu-system-arm") {
        return skip_or_fail("need qemu-system-arm (scripts/setup.sh installs it)");
    }
    let out = Command::new("timeout")
        .args([
            "300",
            "qemu-system-arm",
            "-machine",
            "mps2-an386",
            "-cpu",
            "cortex-m4",
        ])
        .args(["-icount", "shift=0", "-nographic"])
        .args(["-semihosting-config", "enable=on,target=native", "-kernel"])
        .arg(&elf_path)
        .stdin(Stdio::null())
        .output()
        .expect("qemu-system-arm starts");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "the controller firmware exited with {}: {stdout}",
        out.status
    );
    let got: Vec<&str> = stdout
        .lines()
        .map(str::trim)
        .filter(|l| l.starts_with("bex-controller"))
        .collect();
    assert_eq!(got, host_checksums(&bytes), "Cortex-M4 vs host");
    let _ = std::fs::remove_dir_all(&work);
}

#[test]
fn section_sizes_are_read_from_the_elf_header() {
    // A minimal ELF32 LE: header, then the section headers ([null, .text, .shstrtab]), then the
    // section name table.
    let names = b"\0.text\0.shstrtab\0";
    let table = 52;
    let mut elf = vec![0u8; table + 3 * 40];
    elf[..6].copy_from_slice(b"\x7fELF\x01\x01");
    elf[0x20..0x24].copy_from_slice(&(table as u32).to_le_bytes());
    elf[0x2E..0x30].copy_from_slice(&40u16.to_le_bytes());
    elf[0x30..0x32].copy_from_slice(&3u16.to_le_bytes());
    elf[0x32..0x34].copy_from_slice(&2u16.to_le_bytes());
    let strings = elf.len() as u32;
    elf.extend_from_slice(names);
    let text = table + 40;
    elf[text..text + 4].copy_from_slice(&1u32.to_le_bytes());
    elf[text + 20..text + 24].copy_from_slice(&12_345u32.to_le_bytes());
    let shstrtab = table + 80;
    elf[shstrtab..shstrtab + 4].copy_from_slice(&7u32.to_le_bytes());
    elf[shstrtab + 16..shstrtab + 20].copy_from_slice(&strings.to_le_bytes());
    assert_eq!(section_size(&elf, ".text"), Some(12_345));
    assert_eq!(section_size(&elf, ".data"), None);
    assert_eq!(section_size(b"not an elf", ".text"), None);
}
