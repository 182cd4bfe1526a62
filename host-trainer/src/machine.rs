//! The machine a run was trained on, kept beside its config as `machine.toml`.
//!
//! A run is a pure function of its config *on one numerics class of machine*. libtorch's matrix
//! products (MKL) and element-wise kernels (ATen) pick their code path from the CPU's vendor and
//! vector instruction set at start-up, and MKL's blocking also follows the thread count, so the
//! float rounding, and with it every row of `metrics.csv` after the first updates, is the same
//! only on a CPU of the same vendor and instruction set, with the same threads and device.
//! Measured: `results/ablation/be-min-max-T1-S5-s100`, trained on an Intel Xeon (AVX-512) and
//! re-run with the same code on an AMD EPYC (AVX2), agrees in no evaluation row (docs/results.md).
//!
//! So each run records where it ran: one `[[segment]]` per numerics class, from the step at which
//! training started (or resumed) on it. A run resumed on another class gets a second segment and a
//! warning, since from there on it reproduces on neither. The file is provenance, never an input:
//! nothing the trainer computes reads it.
use std::path::Path;

use serde::{Deserialize, Serialize};
use tch::Device;

use crate::run::{RunDir, RunError, write_atomic};

/// What the float rounding of a run depends on, and the CPU's name for the reader.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Machine {
    /// `vendor_id` of `/proc/cpuinfo` (`GenuineIntel`, `AuthenticAMD`), or `unknown`.
    pub vendor: String,
    /// The widest vector instruction set the kernels can dispatch to: `avx512`, `avx2`, `avx`,
    /// `sse4.2` or `baseline`.
    pub isa: String,
    /// Torch's intra-op threads.
    pub threads: i64,
    /// `cpu`, or `cuda:N` (a GPU's kernels round differently again).
    pub device: String,
    /// `model name` of `/proc/cpuinfo`, for the reader (two models of one class round alike).
    pub cpu: String,
}

impl Machine {
    /// This process's machine: `/proc/cpuinfo` (where there is one), torch's thread count and
    /// `device`.
    pub fn here(device: Device) -> Self {
        let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
        Self::from_cpuinfo(&cpuinfo, tch::get_num_threads().into(), device)
    }

    /// The machine `cpuinfo` (the text of `/proc/cpuinfo`) describes; its first processor counts.
    pub fn from_cpuinfo(cpuinfo: &str, threads: i64, device: Device) -> Self {
        let field = |name: &str| {
            cpuinfo.lines().find_map(|line| {
                let (key, value) = line.split_once(':')?;
                (key.trim() == name).then(|| value.trim().to_string())
            })
        };
        let flags = field("flags").unwrap_or_default();
        let has = |flag: &str| flags.split_whitespace().any(|f| f == flag);
        // ATen's AVX-512 kernels need all four of these; MKL's are chosen by the same features.
        let isa = if ["avx512f", "avx512bw", "avx512vl", "avx512dq"]
            .iter()
            .all(|f| has(f))
        {
            "avx512"
        } else if has("avx2") && has("fma") {
            "avx2"
        } else if has("avx") {
            "avx"
        } else if has("sse4_2") {
            "sse4.2"
        } else {
            "baseline"
        };
        Self {
            vendor: field("vendor_id").unwrap_or_else(|| "unknown".into()),
            isa: isa.into(),
            threads,
            device: match device {
                Device::Cpu => "cpu".into(),
                Device::Cuda(i) => format!("cuda:{i}"),
                other => format!("{other:?}").to_lowercase(),
            },
            cpu: field("model name").unwrap_or_else(|| "unknown".into()),
        }
    }

    /// The CPU's numerics class, `vendor-isa` (`GenuineIntel-avx512`), for file names.
    pub fn class(&self) -> String {
        format!("{}-{}", self.vendor, self.isa)
    }

    /// Whether runs on `self` and `other` round alike (everything but the model name).
    pub fn same_numerics(&self, other: &Self) -> bool {
        (&self.vendor, &self.isa, self.threads, &self.device)
            == (&other.vendor, &other.isa, other.threads, &other.device)
    }
}

impl std::fmt::Display for Machine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let threads = if self.threads == 1 {
            "thread"
        } else {
            "threads"
        };
        write!(
            f,
            "{} {} ({}), {} {threads}, {}",
            self.vendor, self.isa, self.cpu, self.threads, self.device
        )
    }
}

/// Training on one numerics class from `from_step` on.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Segment {
    pub from_step: u64,
    #[serde(flatten)]
    pub machine: Machine,
}

/// The contents of `machine.toml`.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Provenance {
    #[serde(rename = "segment", default)]
    pub segments: Vec<Segment>,
}

const HEADER: &str = "# The machines this run was trained on (bex writes this file; see `bex::machine`).\n\
# Its float rounding follows the CPU's vendor and instruction set, the threads and the device:\n\
# a run with one segment re-runs bit for bit on a machine of that class.\n";

impl Provenance {
    /// `path`'s provenance; none when the file is missing (a run from before this file existed).
    pub fn read(path: &Path) -> Result<Self, RunError> {
        let text = match std::fs::read_to_string(path) {
            Ok(text) => text,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Self::default()),
            Err(source) => {
                return Err(RunError::Io {
                    path: path.to_path_buf(),
                    source,
                });
            }
        };
        toml::from_str(&text).map_err(|e| RunError::CorruptMachine {
            path: path.to_path_buf(),
            reason: e.message().to_string(),
        })
    }

    /// The provenance after training (re)starts at `step` on `here`: segments that began after
    /// `step` are dropped (their steps were lost with the checkpoint they never reached), and
    /// `here` starts a segment unless the last one is of its class. With the warning to print
    /// when the run continues on a class other than its earlier steps'.
    pub fn started(mut self, step: u64, here: &Machine) -> (Self, Option<String>) {
        self.segments.retain(|s| s.from_step < step);
        let warning = match self.segments.last() {
            Some(last) if last.machine.same_numerics(here) => return (self, None),
            Some(last) => Some(format!(
                "warning: continuing at step {step} on {here}, where steps {}.. ran on {}: \
                 the float rounding differs between them, so this run will not re-run bit for \
                 bit on either (machine.toml records both)",
                last.from_step, last.machine
            )),
            None => None,
        };
        self.segments.push(Segment {
            from_step: step,
            machine: here.clone(),
        });
        (self, warning)
    }

    fn to_toml(&self) -> String {
        // Every field is a plain string or integer, which TOML always represents.
        let body = toml::to_string(self).expect("provenance serialises");
        format!("{HEADER}{body}")
    }
}

/// Records in `run`'s `machine.toml` that training (re)starts at `step` on `here` (written
/// atomically, only when it changes); returns the warning of [`Provenance::started`].
pub fn record(run: &RunDir, step: u64, here: &Machine) -> Result<Option<String>, RunError> {
    let path = run.machine_path();
    let before = Provenance::read(&path)?;
    let (after, warning) = before.clone().started(step, here);
    if after != before {
        write_atomic(&path, after.to_toml().as_bytes())?;
    }
    Ok(warning)
}

#[cfg(test)]
mod tests {
    use super::*;

    const XEON: &str = "processor\t: 0\nvendor_id\t: GenuineIntel\nmodel name\t: Intel(R) Xeon(R) \
        Platinum 8480C\nflags\t\t: fpu sse4_2 avx avx2 fma avx512f avx512dq avx512bw avx512vl\n\n\
        processor\t: 1\nvendor_id\t: GenuineIntel\n";
    const EPYC: &str = "processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC\n\
        flags\t\t: fpu sse4_2 avx avx2 fma avx512f\n";

    fn xeon() -> Machine {
        Machine::from_cpuinfo(XEON, 1, Device::Cpu)
    }

    #[test]
    fn cpuinfo_gives_vendor_instruction_set_and_model() {
        let x = xeon();
        assert_eq!(
            (x.vendor.as_str(), x.isa.as_str(), x.cpu.as_str()),
            ("GenuineIntel", "avx512", "Intel(R) Xeon(R) Platinum 8480C")
        );
        // avx512f alone is not ATen's AVX-512 (it needs bw, vl and dq too).
        let e = Machine::from_cpuinfo(EPYC, 1, Device::Cpu);
        assert_eq!(
            (e.vendor.as_str(), e.isa.as_str()),
            ("AuthenticAMD", "avx2")
        );
        assert_eq!(e.class(), "AuthenticAMD-avx2");
        let none = Machine::from_cpuinfo("", 2, Device::Cuda(0));
        assert_eq!(
            (
                none.vendor.as_str(),
                none.isa.as_str(),
                none.device.as_str()
            ),
            ("unknown", "baseline", "cuda:0")
        );
    }

    #[test]
    fn a_resume_on_the_same_class_adds_nothing_and_another_class_warns() {
        let x = xeon();
        let (p, warning) = Provenance::default().started(0, &x);
        assert_eq!((p.segments.len(), warning), (1, None));
        // Another Xeon model of the same class rounds alike: no new segment.
        let other_model = Machine {
            cpu: "Intel(R) Xeon(R) Gold 6338".into(),
            ..x.clone()
        };
        let (same, warning) = p.clone().started(20_000, &other_model);
        assert_eq!((same.clone(), warning), (p.clone(), None));
        let epyc = Machine::from_cpuinfo(EPYC, 1, Device::Cpu);
        let (mixed, warning) = p.clone().started(20_000, &epyc);
        assert_eq!(mixed.segments.len(), 2);
        assert_eq!(mixed.segments[1].from_step, 20_000);
        let warning = warning.expect("a class change warns");
        assert!(warning.contains("step 20000") && warning.contains("AuthenticAMD avx2"));
        // Two threads round differently from one.
        let (_, warning) = p.started(10_000, &Machine { threads: 2, ..x });
        assert!(warning.is_some());
    }

    #[test]
    fn segments_past_the_resumed_checkpoint_are_dropped() {
        let (x, e) = (xeon(), Machine::from_cpuinfo(EPYC, 1, Device::Cpu));
        let (p, _) = Provenance::default().started(0, &x);
        let (p, _) = p.started(30_000, &e);
        // Killed before its first checkpoint on the EPYC: resuming from step 20 000 on the Xeon
        // again leaves one segment, and no warning.
        let (p, warning) = p.started(20_000, &x);
        assert_eq!((p.segments.len(), warning), (1, None));
        // A fresh start (step 0, e.g. a run whose only checkpoint was lost) replaces everything.
        let (p, warning) = p.started(0, &e);
        assert_eq!((p.segments.len(), warning), (1, None));
        assert_eq!(p.segments[0].machine, e);
    }

    #[test]
    fn the_file_round_trips_and_a_corrupt_one_is_named() {
        let dir = std::env::temp_dir().join(format!("bex-machine-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("machine.toml");
        assert_eq!(Provenance::read(&path).unwrap(), Provenance::default());
        let (p, _) = Provenance::default().started(0, &xeon());
        let (p, _) = p.started(10_000, &Machine::from_cpuinfo(EPYC, 1, Device::Cpu));
        std::fs::write(&path, p.to_toml()).unwrap();
        assert_eq!(Provenance::read(&path).unwrap(), p);
        std::fs::write(&path, "[[segment]]\nfrom_step = \"ten\"\n").unwrap();
        let err = Provenance::read(&path).unwrap_err().to_string();
        assert!(err.contains("machine.toml"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
