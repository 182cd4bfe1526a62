//! The robot explores, the host learns: bex-core's int8 controller in the training loop.
//!
//! With `bex train --explorer int8|pil|hil:DEVICE` every exploration step's action is the
//! controller's bounded choice for that observation (the run's N, S, T and normalisation, in the
//! pushed weights file), and that executed action is what the replay buffer stores. The
//! controller runs in this process (`int8`: the firmware's own server loop on a thread), as
//! firmware on the emulated Cortex-M4 (`pil`: QEMU) or on a board over a serial line (`hil`);
//! the task stays on the host, and on a real robot its place is taken by the robot's sensors:
//! this module only ever sees "an observation came in", never where from.
//!
//! Owns the controller's side of a run: the session ([`firmware_sim::robot::Robot`]), the
//! pushes of fresh weights every `push_every` steps (the file the trainer quantises through the
//! `bex export` path on recent replay states: `train.rs`, which this module never imports), the
//! next tick sent ahead while the host learns, the sampler's state (set by the host at every episode start and before every
//! checked tick, from the run's SELECT stream, so checkpoints and resumes are exact), the tick
//! costs against the deadline, the faithfulness checks (on a sample of ticks the host's own int8
//! twin must choose the same action bits, and the float BE rule on the same observation and
//! draws is compared with the int8 choice), the recovery from a broken session (re-established,
//! the live model re-sent, the tick retried: no transition lost or duplicated), and the columns
//! this adds to `metrics.csv` and the `pushes.csv` log. It never trains.
use std::path::{Path, PathBuf};
use std::time::Instant;

use bex_core::export::{FloatActor, FloatTwin};
use bex_core::pil;
use firmware_sim::robot::{Explored, InProcess, Robot, RobotError, Wire, host_tick};
use serde::{Deserialize, Serialize};

use bex_core::export::{ActionMap, FloatEnsemble};

use crate::tasks::TaskInfo;

/// The file in a run directory that holds its [`RobotSpec`] (absent: the float explorer).
pub const SPEC_FILE: &str = "explorer.toml";
/// The file in a run directory listing its pushes, one line each.
pub const PUSHES_FILE: &str = "pushes.csv";
/// The folder in a run directory holding every pushed model, `v<version>.bexq`.
pub const MODELS_DIR: &str = "pushes";

/// Where the run in `run_dir` keeps pushed model `version`.
pub fn model_path(run_dir: &Path, version: u32) -> PathBuf {
    run_dir.join(MODELS_DIR).join(format!("v{version}.bexq"))
}

/// Every push `pushes.csv` lists.
pub fn read_pushes(run_dir: &Path) -> Result<Vec<PushRecord>, csv::Error> {
    csv::Reader::from_path(run_dir.join(PUSHES_FILE))?
        .deserialize()
        .collect()
}

/// Consecutive failed attempts to re-establish a session before the run stops.
const RECONNECT_ATTEMPTS: u32 = 3;
/// Consecutive refused pushes before the run stops.
const REFUSALS_BEFORE_STOP: u32 = 3;
/// Default RAM slot of the in-process controller (the QEMU firmware's own default).
const IN_PROCESS_SLOT: usize = 512 * 1024;

/// Who chooses the exploration action.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum Explorer {
    /// The float policy and rule on the host (today's `bex train`).
    Float,
    /// bex-core's controller in this process.
    Int8,
    /// The controller firmware under QEMU (the emulated Cortex-M4).
    Pil,
    /// The controller firmware on a board behind this serial device.
    Hil(PathBuf),
}

impl std::str::FromStr for Explorer {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "float" => Ok(Self::Float),
            "int8" => Ok(Self::Int8),
            "pil" => Ok(Self::Pil),
            _ => match s.strip_prefix("hil:") {
                Some(device) if !device.is_empty() => Ok(Self::Hil(device.into())),
                _ => Err(format!(
                    "unknown explorer `{s}`: use float, int8, pil or hil:DEVICE (e.g. hil:/dev/ttyACM0)"
                )),
            },
        }
    }
}

impl TryFrom<String> for Explorer {
    type Error = String;
    fn try_from(s: String) -> Result<Self, String> {
        s.parse()
    }
}

impl From<Explorer> for String {
    fn from(e: Explorer) -> String {
        e.to_string()
    }
}

impl std::fmt::Display for Explorer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Float => f.write_str("float"),
            Self::Int8 => f.write_str("int8"),
            Self::Pil => f.write_str("pil"),
            Self::Hil(device) => write!(f, "hil:{}", device.display()),
        }
    }
}

/// What a missed deadline does.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum OnMiss {
    /// Say so (at once, and with the counts in every `metrics.csv` row) and go on.
    Warn,
    /// Stop the run at the first missed tick (exit code [`EXIT_DEADLINE`]); it resumes.
    Stop,
}

/// How a run's controller explores: saved as `explorer.toml` in the run directory, so a resumed
/// run explores as it began. Like the config, part of what the run's numbers are a function of.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotSpec {
    /// Who chooses: int8, pil or hil:DEVICE.
    pub explorer: Explorer,
    /// Environment steps between pushes of fresh weights (K).
    pub push_every: u64,
    /// Tick deadline in microseconds of the controller's time: with it the anytime selection
    /// scores only the candidates that fit; without, every candidate is scored and ticks are
    /// measured against the task's control period.
    pub deadline_us: Option<f64>,
    /// What a tick over the deadline does.
    pub on_deadline_miss: OnMiss,
    /// Every this many exploration steps (and at every episode start) the tick is checked: the
    /// host's int8 twin must choose the same action bits, and the float rule is compared.
    pub check_every: u64,
    /// The microcontroller's clock in MHz (QEMU's instructions and a board's cycles to time).
    pub mcu_mhz: f64,
    /// `hil`: the line rate.
    pub baud: u32,
    /// `hil`: longest wait for an answer, milliseconds.
    pub timeout_ms: u64,
}

/// The keys of `explorer.toml`: what a study file may set beside the config keys (`bex sweep`).
pub const SPEC_KEYS: [&str; 8] = [
    "explorer",
    "push_every",
    "deadline_us",
    "on_deadline_miss",
    "check_every",
    "mcu_mhz",
    "baud",
    "timeout_ms",
];

impl RobotSpec {
    /// The spec that `keys` (some of [`SPEC_KEYS`], `explorer` among them) give, the others at
    /// their defaults: `None` for `explorer = "float"` (which ignores the rest), an error naming
    /// what is wrong otherwise.
    pub fn from_keys(keys: &toml::Table) -> Result<Option<Self>, String> {
        let explorer: Explorer = match keys.get("explorer") {
            Some(toml::Value::String(name)) => name.parse()?,
            Some(other) => return Err(format!("`explorer` = {other} is not an explorer name")),
            None => {
                let key = keys.keys().next().map_or("", String::as_str);
                return Err(format!(
                    "`{key}` is a setting of the controller in the loop: give `explorer` too (int8, pil or hil:DEVICE)"
                ));
            }
        };
        if explorer == Explorer::Float {
            return Ok(None);
        }
        let defaults = toml::Table::try_from(Self::new(explorer)).map_err(|e| e.to_string())?;
        let with = |keys: &mut dyn Iterator<Item = (&String, &toml::Value)>| {
            let mut table = defaults.clone();
            table.extend(keys.map(|(k, v)| (k.clone(), v.clone())));
            table.try_into::<Self>()
        };
        // One key at a time first, so an error names its key.
        for (key, value) in keys {
            if let Err(e) = with(&mut std::iter::once((key, value))) {
                return Err(format!("`{key}` = {value}: {}", e.message()));
            }
        }
        let spec = with(&mut keys.iter()).map_err(|e| e.message().to_string())?;
        spec.validate()?;
        Ok(Some(spec))
    }

    /// The spec in one line, as `explorer.toml` has it (`explorer="pil", push_every=1000, ...`).
    pub fn summary(&self) -> String {
        toml::Table::try_from(self)
            .map(|t| {
                t.iter()
                    .map(|(k, v)| format!("{k}={v}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            })
            .unwrap_or_default()
    }

    /// The defaults for `explorer`.
    pub fn new(explorer: Explorer) -> Self {
        Self {
            explorer,
            push_every: 1000,
            deadline_us: None,
            on_deadline_miss: OnMiss::Warn,
            check_every: 100,
            mcu_mhz: 168.0,
            baud: firmware_sim::hil::DEFAULT_BAUD,
            timeout_ms: 2000,
        }
    }

    /// Whether the values can run.
    pub fn validate(&self) -> Result<(), String> {
        if self.explorer == Explorer::Float {
            return Err("a robot spec needs a controller explorer (int8, pil, hil:DEVICE)".into());
        }
        if self.push_every == 0 || self.check_every == 0 {
            return Err("--push-every and --check-every must be at least 1".into());
        }
        if self
            .deadline_us
            .is_some_and(|d| !(d.is_finite() && d > 0.0))
        {
            return Err("--deadline-us must be a positive number of microseconds".into());
        }
        if !(self.mcu_mhz.is_finite() && self.mcu_mhz > 0.0) {
            return Err("--mcu-mhz must be a positive number".into());
        }
        Ok(())
    }

    /// Whether a run explored with `self` continues the same with `other`: everything the run's
    /// numbers depend on is equal (the board's device path, line rate and timeout may change,
    /// as a board plugged into another port does).
    pub fn same_run(&self, other: &Self) -> bool {
        let kind = |e: &Explorer| std::mem::discriminant(e);
        kind(&self.explorer) == kind(&other.explorer)
            && (self.push_every, self.check_every) == (other.push_every, other.check_every)
            && self.deadline_us == other.deadline_us
            && self.on_deadline_miss == other.on_deadline_miss
            && self.mcu_mhz == other.mcu_mhz
    }

    /// The spec saved in `run_dir`, if any.
    pub fn load(run_dir: &Path) -> Result<Option<Self>, RobotFailure> {
        let path = run_dir.join(SPEC_FILE);
        let text = match std::fs::read_to_string(&path) {
            Ok(text) => text,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(RobotFailure::Spec(format!("{}: {e}", path.display()))),
        };
        let spec: Self = toml::from_str(&text)
            .map_err(|e| RobotFailure::Spec(format!("{}: {}", path.display(), e.message())))?;
        spec.validate()
            .map_err(|e| RobotFailure::Spec(format!("{}: {e}", path.display())))?;
        Ok(Some(spec))
    }

    /// Saves the spec into `run_dir` (atomically).
    pub fn save(&self, run_dir: &Path) -> std::io::Result<()> {
        let text = toml::to_string(self).map_err(std::io::Error::other)?;
        crate::fsio::write_atomic(&run_dir.join(SPEC_FILE), text.as_bytes())
    }

    /// Clock counts per microsecond of the controller's clock.
    fn counts_per_us(&self) -> f64 {
        match self.explorer {
            Explorer::Int8 => 1000.0,
            _ => self.mcu_mhz,
        }
    }
}

/// Exit code: the controller was lost and could not be reached again.
pub const EXIT_LOST: u8 = 12;
/// Exit code: the controller refused the pushes.
pub const EXIT_REFUSED: u8 = 13;
/// Exit code: a tick missed its deadline and `--on-deadline-miss stop` was given.
pub const EXIT_DEADLINE: u8 = 14;
/// Exit code: the model cannot run on the controller, or the controller cannot be started.
pub const EXIT_UNFIT: u8 = 15;

/// Why the controller in the loop stopped a run, one sentence each, each with its exit code.
#[derive(Debug, thiserror::Error)]
pub enum RobotFailure {
    #[error("explorer: {0}")]
    Spec(String),
    /// The controller cannot be started (a tool or device missing), or cannot hold the model.
    #[error("explorer: {0}")]
    Unfit(String),
    #[error(
        "explorer: lost {wire} at step {step} and could not reach it again ({attempts} attempts): {last}; the run resumes from its last checkpoint with --resume"
    )]
    Lost {
        wire: String,
        step: u64,
        attempts: u32,
        last: String,
    },
    #[error(
        "explorer: {wire} refused {refusals} pushes in a row at step {step} (last: {last}); the old model kept running; the run resumes from its last checkpoint with --resume"
    )]
    Refused {
        wire: String,
        step: u64,
        refusals: u32,
        last: String,
    },
    #[error(
        "explorer: tick at step {step} took {took_us:.0} us, over its {deadline_us:.0} us deadline (--on-deadline-miss stop); the run resumes from its last checkpoint with --resume"
    )]
    Deadline {
        step: u64,
        took_us: f64,
        deadline_us: f64,
    },
    #[error("explorer: {0}")]
    Tick(String),
    #[error("cannot write {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

impl RobotFailure {
    /// The process exit code of this failure.
    pub fn exit_code(&self) -> u8 {
        match self {
            Self::Spec(_) | Self::Tick(_) | Self::Io { .. } => 1,
            Self::Unfit(_) => EXIT_UNFIT,
            Self::Lost { .. } => EXIT_LOST,
            Self::Refused { .. } => EXIT_REFUSED,
            Self::Deadline { .. } => EXIT_DEADLINE,
        }
    }
}

/// A fault to inject (the fault tests drive the library with these; no flag exposes them).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Fault {
    /// The controller dies just before the tick of this step (QEMU killed, a board reset).
    KillAt(u64),
    /// A garbled frame goes out just before the tick of this step.
    GarbleAt(u64),
    /// The link drops in the middle of push number `n` (1-based; a re-sent push counts again).
    DropDuringPush(u32),
    /// Push number `n` has one byte flipped on the wire (its CRC no longer matches).
    CorruptPush(u32),
    /// The controller dies just before the tick of this step and cannot be reached again (a
    /// board unplugged).
    UnplugAt(u64),
}

/// One push, as `pushes.csv` lists it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PushRecord {
    /// Environment step before which it went live (its transitions start here).
    pub step: u64,
    /// The model version.
    pub version: u32,
    /// The file's bytes.
    pub file_bytes: usize,
    /// Bytes on the wire (frames included).
    pub wire_bytes: usize,
    /// Wall seconds from export start to commit.
    pub seconds: f64,
    /// Of which the export (quantisation).
    pub export_seconds: f64,
    /// `ok`, `refused: <why>`, `resent` (the live model again, to a re-established session).
    pub outcome: String,
}

/// The controller columns of a `metrics.csv` row (runs with a controller explorer only), over
/// the window since the previous row.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RobotColumns {
    /// The model version that chose the window's first and last transitions (each transition's
    /// own: `pushes.csv`).
    pub version_first: Option<u32>,
    pub version_last: Option<u32>,
    /// Pushes committed, their summed wall seconds and the last one's file bytes.
    pub pushes: u64,
    pub push_seconds: f64,
    pub push_bytes: Option<usize>,
    /// Pushes the controller refused (the old model kept running).
    pub push_refusals: u64,
    /// Sessions re-established after a fault.
    pub restarts: u64,
    /// Controller ticks, those over the deadline, their mean and largest cost in microseconds of
    /// the controller's clock, and the mean candidates scored.
    pub ticks: u64,
    pub ticks_missed: u64,
    pub tick_us_mean: Option<f64>,
    pub tick_us_max: Option<f64>,
    pub scored_mean: Option<f64>,
    /// Checked ticks, the rate at which the float rule (same observation, same draws, the
    /// current float networks) executes the int8 choice's candidate, and ticks where the host's
    /// int8 twin chose other action bits than the controller (0 unless a controller is broken).
    pub checks: u64,
    pub same_candidate: Option<f64>,
    /// The same rate against the float networks the live model was quantised from (the
    /// quantisation's share alone), over the checks where they were known.
    pub same_candidate_pushed: Option<f64>,
    pub twin_mismatches: u64,
}

/// The column names [`RobotColumns`] adds to `metrics.csv`, in order.
pub const COLUMNS: [&str; 16] = [
    "version_first",
    "version_last",
    "pushes",
    "push_seconds",
    "push_bytes",
    "push_refusals",
    "restarts",
    "ticks",
    "ticks_missed",
    "tick_us_mean",
    "tick_us_max",
    "scored_mean",
    "checks",
    "same_candidate",
    "same_candidate_pushed",
    "twin_mismatches",
];

/// The running sums behind [`RobotColumns`]; saved in checkpoints.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RobotWindow {
    pub version_first: Option<u32>,
    pub version_last: Option<u32>,
    pub pushes: u64,
    pub push_seconds: f64,
    pub push_bytes: Option<usize>,
    pub push_refusals: u64,
    pub restarts: u64,
    pub ticks: u64,
    pub ticks_missed: u64,
    pub tick_us_sum: f64,
    pub tick_us_max: f64,
    pub scored_sum: u64,
    pub checks: u64,
    pub same: u64,
    pub checks_pushed: u64,
    pub same_pushed: u64,
    pub twin_mismatches: u64,
}

impl RobotWindow {
    /// Closes the window into its columns and starts the next one.
    pub fn take(&mut self) -> RobotColumns {
        let w = std::mem::take(self);
        let per = |sum: f64, n: u64| (n > 0).then(|| sum / n as f64);
        RobotColumns {
            version_first: w.version_first,
            version_last: w.version_last,
            pushes: w.pushes,
            push_seconds: w.push_seconds,
            push_bytes: w.push_bytes,
            push_refusals: w.push_refusals,
            restarts: w.restarts,
            ticks: w.ticks,
            ticks_missed: w.ticks_missed,
            tick_us_mean: per(w.tick_us_sum, w.ticks),
            tick_us_max: (w.ticks > 0).then_some(w.tick_us_max),
            scored_mean: per(w.scored_sum as f64, w.ticks),
            checks: w.checks,
            same_candidate: per(w.same as f64, w.checks),
            same_candidate_pushed: per(w.same_pushed as f64, w.checks_pushed),
            twin_mismatches: w.twin_mismatches,
        }
    }
}

/// What a checkpoint keeps of the controller: the live model, its version, the push schedule,
/// the window and the push log. The sampler's state needs no place: the host sets it at every
/// episode start, and checkpoints are taken between episodes.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RobotState {
    pub version: u32,
    pub last_push: u64,
    pub pushes_made: u32,
    pub refusals_in_row: u32,
    /// Ticks since the last checked one.
    pub since_check: u64,
    pub window: RobotWindow,
    pub log: Vec<PushRecord>,
}

/// One seed's controller in the loop.
pub struct RobotSeat {
    spec: RobotSpec,
    obs_dim: usize,
    action_dim: usize,
    action_map: ActionMap,
    control_period_us: f64,
    /// The model the controller started with (version 0); a fresh session of `pil` embeds it.
    initial: Vec<u8>,
    /// The pil firmware image built around [`Self::initial`].
    image: Option<PathBuf>,
    robot: Option<Robot>,
    /// The live model's bytes (`None` before the first push).
    live: Option<Vec<u8>>,
    state: RobotState,
    /// Pushes attempted in this process (the fault plan counts them).
    attempts: u32,
    /// Whether the sampler must be set before the next tick (an episode start, a new session).
    reseed: bool,
    /// The run directory (`pushes.csv`).
    run_dir: PathBuf,
    faults: Vec<Fault>,
    first_miss_said: bool,
    /// The observation of a tick sent ahead ([`Self::prefetch`]), whose answer is on its way.
    pending: Option<Vec<f32>>,
    /// The float networks the live model was quantised from (`None` after a resume, until the
    /// next push: checkpoints do not carry them).
    pushed: Option<FloatNetworks>,
    /// A fault made the controller unreachable ([`Fault::UnplugAt`]).
    unplugged: bool,
}

impl RobotSeat {
    /// The controller of a run of `info`'s task with `spec`, started on `initial` (a weights file
    /// of the run's architecture: the fresh agent's): the session is opened and the model
    /// checked against the controller's capacities now, before any training step.
    pub fn start(
        spec: &RobotSpec,
        info: &TaskInfo,
        initial: Vec<u8>,
        run_dir: &Path,
        faults: Vec<Fault>,
    ) -> Result<Self, RobotFailure> {
        spec.validate().map_err(RobotFailure::Spec)?;
        let mut seat = Self {
            spec: spec.clone(),
            obs_dim: info.obs_dim,
            action_dim: info.action_dim,
            action_map: ActionMap::from_bounds(&info.action_low, &info.action_high),
            control_period_us: info.dt * 1e6,
            initial,
            image: None,
            robot: None,
            live: None,
            state: RobotState::default(),
            attempts: 0,
            reseed: true,
            run_dir: run_dir.to_path_buf(),
            faults,
            first_miss_said: false,
            pending: None,
            pushed: None,
            unplugged: false,
        };
        if spec.explorer == Explorer::Pil {
            // Said before the firmware is built: QEMU is what a missing tool most often is.
            firmware_sim::pil::check_qemu()
                .map_err(|e| RobotFailure::Unfit(format!("cannot start the controller: {e}")))?;
            // The firmware is sized for (and starts on) the run's first model.
            let model = run_dir.join("explorer-initial.bexq");
            crate::fsio::write_atomic(&model, &seat.initial)
                .map_err(|e| RobotFailure::Spec(format!("{}: {e}", model.display())))?;
            let image = firmware_sim::pil::build_image(&model, firmware_sim::pil::FIRMWARE_BIN)
                .map_err(|e| RobotFailure::Unfit(format!("cannot start the controller: {e}")))?;
            seat.image = Some(image);
        }
        let robot = seat.connect().map_err(|e| match e {
            RobotError::DoesNotFit(why) => {
                RobotFailure::Unfit(format!("the model cannot run on the controller: {why}"))
            }
            other => RobotFailure::Unfit(format!("cannot start the controller: {other}")),
        })?;
        robot.check_fits(&seat.initial).map_err(|e| {
            RobotFailure::Unfit(format!("the model cannot run on the controller: {e}"))
        })?;
        seat.robot = Some(robot);
        Ok(seat)
    }

    /// A new session: the wire started and `Hello` answered.
    fn connect(&self) -> Result<Robot, RobotError> {
        if self.unplugged {
            return Err(RobotError::Link(firmware_sim::SimError::SerialDevice(
                "the controller is unplugged (fault test)".into(),
            )));
        }
        let wire: Box<dyn Wire> = match &self.spec.explorer {
            Explorer::Int8 => Box::new(
                InProcess::start(self.initial.clone(), IN_PROCESS_SLOT)
                    .map_err(RobotError::Link)?,
            ),
            Explorer::Pil => {
                let qemu = firmware_sim::pil::check_qemu().map_err(RobotError::Link)?;
                let image = self.image.as_deref().unwrap_or(Path::new("missing"));
                Box::new(
                    firmware_sim::pil::Session::start(
                        &qemu,
                        image,
                        bex_core::Mode::Bounded,
                        self.obs_dim,
                        self.action_dim,
                    )
                    .map_err(RobotError::Link)?,
                )
            }
            Explorer::Hil(device) => Box::new(
                firmware_sim::hil::Board::connect(
                    device,
                    self.spec.baud,
                    std::time::Duration::from_millis(self.spec.timeout_ms),
                    bex_core::Mode::Bounded,
                    self.obs_dim,
                    self.action_dim,
                )
                .map_err(RobotError::Link)?,
            ),
            Explorer::Float => unreachable!("validated: a robot seat has a controller"),
        };
        Robot::open(wire, self.obs_dim, self.action_dim)
    }

    /// What a checkpoint keeps.
    pub fn state(&self) -> &RobotState {
        &self.state
    }

    /// The live model's bytes (checkpoints carry them).
    pub fn live(&self) -> Option<&[u8]> {
        self.live.as_deref()
    }

    /// Puts back a checkpoint's state and live model; the next tick re-sends the model to the
    /// session (same version) and sets the sampler.
    pub fn restore(
        &mut self,
        state: RobotState,
        live: Option<Vec<u8>>,
    ) -> Result<(), RobotFailure> {
        self.state = state;
        self.live = live;
        self.reseed = true;
        if let Some(bytes) = self.live.clone() {
            self.resend(&bytes, 0)?;
        }
        Ok(())
    }

    /// Closes the metrics window.
    pub fn take_columns(&mut self) -> RobotColumns {
        self.state.window.take()
    }

    /// The next tick starts an episode: the host sets the sampler before it.
    pub fn episode_started(&mut self) {
        self.reseed = true;
    }

    /// Whether a push is due before the tick of `step`.
    pub fn push_due(&self, step: u64) -> bool {
        self.live.is_none() || step >= self.state.last_push + self.spec.push_every
    }

    /// Pushes `file` (quantised in `export_seconds` from `networks`, the trainer's current
    /// ones) as the next version before the tick of `step`. A refused push is logged and the old
    /// model keeps running; the next step tries again (the run stops after three in a row).
    pub fn push(
        &mut self,
        step: u64,
        file: Vec<u8>,
        export_seconds: f64,
        networks: FloatNetworks,
    ) -> Result<(), RobotFailure> {
        let start = Instant::now();
        let version = self.state.version + 1;
        self.attempts += 1;
        let attempt = self.attempts;
        let mut drop_mid = take_fault(&mut self.faults, Fault::DropDuringPush(attempt));
        let corrupt = take_fault(&mut self.faults, Fault::CorruptPush(attempt));
        let result = self.with_session(step, |robot, _| {
            if std::mem::take(&mut drop_mid) {
                // Begin and the first chunk, then the line goes.
                robot.push_partial(&file, version, 1)?;
                robot.wire_mut().kill();
            }
            robot.push_with(&file, version, |offset, bytes| {
                if corrupt
                    && offset == 0
                    && let Some(b) = bytes.get_mut(bytes.len() / 2)
                {
                    *b ^= 0x40;
                }
            })
        });
        let seconds = export_seconds + start.elapsed().as_secs_f64();
        let record = |outcome: String, wire_bytes| PushRecord {
            step,
            version,
            file_bytes: file.len(),
            wire_bytes,
            seconds,
            export_seconds,
            outcome,
        };
        match result {
            Ok(pushed) => {
                // Every transition's weights stay auditable: pushes/v<version>.bexq.
                let dir = self.run_dir.join(MODELS_DIR);
                let path = model_path(&self.run_dir, version);
                std::fs::create_dir_all(&dir)
                    .and_then(|()| crate::fsio::write_atomic(&path, &file))
                    .map_err(|source| RobotFailure::Io { path, source })?;
                self.state.version = version;
                self.state.last_push = step;
                self.state.pushes_made += 1;
                self.state.refusals_in_row = 0;
                let w = &mut self.state.window;
                w.pushes += 1;
                w.push_seconds += seconds;
                w.push_bytes = Some(file.len());
                self.state.log.push(record("ok".into(), pushed.wire_bytes));
                self.live = Some(file);
                self.pushed = Some(networks);
            }
            Err(PushOrFail::Refused(why)) => {
                self.state.refusals_in_row += 1;
                self.state.window.push_refusals += 1;
                eprintln!(
                    "explorer: step {step}: push of model {version} refused ({why}); model {} keeps running",
                    self.state.version
                );
                self.state.log.push(record(format!("refused: {why}"), 0));
                if self.state.refusals_in_row >= REFUSALS_BEFORE_STOP {
                    return Err(RobotFailure::Refused {
                        wire: self.wire_name(),
                        step,
                        refusals: self.state.refusals_in_row,
                        last: why,
                    });
                }
            }
            Err(PushOrFail::Fail(failure)) => return Err(failure),
        }
        self.write_log()?;
        Ok(())
    }

    fn wire_name(&self) -> String {
        self.robot
            .as_ref()
            .map_or_else(|| self.spec.explorer.to_string(), Robot::name)
    }

    /// `pushes.csv`, rewritten from the log (atomically: a kill leaves the old file).
    fn write_log(&self) -> Result<(), RobotFailure> {
        let mut csv = csv::Writer::from_writer(Vec::new());
        for record in &self.state.log {
            csv.serialize(record)
                .map_err(|e| RobotFailure::Spec(format!("pushes.csv: {e}")))?;
        }
        let bytes = csv
            .into_inner()
            .map_err(|e| RobotFailure::Spec(format!("pushes.csv: {e}")))?;
        let path = self.run_dir.join(PUSHES_FILE);
        crate::fsio::write_atomic(&path, &bytes).map_err(|source| RobotFailure::Io { path, source })
    }

    /// Runs `f` on the session, re-establishing it (a new session, the live model re-sent with
    /// its version, the sampler set again) when the link breaks, up to [`RECONNECT_ATTEMPTS`]
    /// times in a row; a refusal is returned as such.
    fn with_session<T>(
        &mut self,
        step: u64,
        mut f: impl FnMut(&mut Robot, &[Fault]) -> Result<T, RobotError>,
    ) -> Result<T, PushOrFail> {
        let mut attempts = 0;
        loop {
            let broken = match self.robot.as_mut() {
                Some(robot) => match f(robot, &self.faults) {
                    Ok(value) => return Ok(value),
                    Err(RobotError::Refused { code, .. }) if code == pil::FRAME_ERROR => {
                        "the controller could not decode a frame".to_string()
                    }
                    Err(e @ RobotError::Refused { .. }) => {
                        return Err(PushOrFail::Refused(e.to_string()));
                    }
                    Err(RobotError::DoesNotFit(why)) => {
                        return Err(PushOrFail::Fail(RobotFailure::Unfit(format!(
                            "the model cannot run on the controller: {why}"
                        ))));
                    }
                    Err(e) => e.to_string(),
                },
                None => "no session".to_string(),
            };
            attempts += 1;
            let wire = self.wire_name();
            if attempts > RECONNECT_ATTEMPTS {
                return Err(PushOrFail::Fail(RobotFailure::Lost {
                    wire,
                    step,
                    attempts: RECONNECT_ATTEMPTS,
                    last: broken,
                }));
            }
            eprintln!("explorer: step {step}: {broken}; re-establishing the session with {wire}");
            self.robot = None;
            match self.reestablish() {
                Ok(robot) => {
                    self.robot = Some(robot);
                    self.state.window.restarts += 1;
                    self.reseed = true;
                }
                Err(e) => eprintln!("explorer: step {step}: {e}"),
            }
        }
    }

    /// A new session with the live model re-sent (same version).
    fn reestablish(&mut self) -> Result<Robot, RobotError> {
        let mut robot = self.connect()?;
        if let Some(live) = &self.live {
            robot.push(live, self.state.version)?;
        }
        Ok(robot)
    }

    /// Sends the live model to the current session (after a resume).
    fn resend(&mut self, bytes: &[u8], step: u64) -> Result<(), RobotFailure> {
        let version = self.state.version;
        match self.with_session(step, |robot, _| robot.push(bytes, version)) {
            Ok(_) => Ok(()),
            Err(PushOrFail::Refused(why)) => Err(RobotFailure::Refused {
                wire: self.wire_name(),
                step,
                refusals: 1,
                last: why,
            }),
            Err(PushOrFail::Fail(failure)) => Err(failure),
        }
    }

    /// The tick budget in the controller's clock counts.
    fn budget(&self) -> Option<u64> {
        self.spec
            .deadline_us
            .map(|us| (us * self.spec.counts_per_us()) as u64)
    }

    /// Sends the tick of `step` for `obs` ahead, so the controller computes it while the host
    /// learns (as a robot ticks while its trainer learns): only when that tick is a plain one
    /// (no push, no sampler to set, no check due, no fault planned), so its answer is exactly
    /// what [`Self::explore`] would have got. A send that fails leaves the tick to `explore`.
    pub fn prefetch(&mut self, step: u64, obs: &[f32]) {
        let plain = self.live.is_some()
            && self.pending.is_none()
            && !self.reseed
            && !self.push_due(step)
            && self.state.since_check + 1 < self.spec.check_every
            && !self
                .faults
                .iter()
                .any(|f| matches!(f, Fault::KillAt(s) | Fault::GarbleAt(s) | Fault::UnplugAt(s) if *s == step));
        let budget = self.budget();
        if let (true, Some(robot)) = (plain, self.robot.as_mut())
            && robot.send_explore(obs, budget).is_ok()
        {
            self.pending = Some(obs.to_vec());
        }
    }

    /// The controller's action for `obs` at `step` (env units), and what it checked. `next_state`
    /// draws a fresh sampler state from the run's SELECT stream when the host sets one; `twin`
    /// gives the current float networks for a checked tick.
    pub fn explore(
        &mut self,
        step: u64,
        obs: &[f32],
        mut next_state: impl FnMut() -> [u64; 2],
        twin: impl FnOnce() -> Option<FloatNetworks>,
    ) -> Result<Vec<f32>, RobotFailure> {
        if self.live.is_none() {
            return Err(RobotFailure::Tick("no model has been pushed".into()));
        }
        self.state.since_check += 1;
        let check = self.reseed || self.state.since_check >= self.spec.check_every;
        let budget = self.budget();
        // A tick sent ahead: its answer, if the session held (else the tick runs below).
        if let Some(sent) = self.pending.take()
            && let Some(robot) = self.robot.as_mut()
        {
            let answer = robot.receive_explored();
            if let (Ok(explored), true) = (answer, sent == obs && !check) {
                return self.finish_tick(step, explored);
            }
        }
        if take_fault(&mut self.faults, Fault::UnplugAt(step)) {
            self.unplugged = true;
            self.faults.push(Fault::KillAt(step));
        }
        if take_fault(&mut self.faults, Fault::KillAt(step))
            && let Some(robot) = self.robot.as_mut()
        {
            robot.wire_mut().kill();
        }
        if take_fault(&mut self.faults, Fault::GarbleAt(step))
            && let Some(robot) = self.robot.as_mut()
        {
            // A length prefix of zero: no frame starts so.
            let _ = robot.wire_mut().inject(&[0, 0, 0, 0]);
        }
        // Set the sampler when due; a session re-established inside the exchange is set again
        // (from the next state of the stream) before the tick is retried.
        let (explored, state): (Explored, Option<[u64; 2]>) = loop {
            let reseed = self.reseed || check;
            let s = if reseed { Some(next_state()) } else { None };
            let result = self.with_session(step, |robot, _| {
                if let Some(s) = s {
                    robot.set_rng(s)?;
                }
                robot.explore(obs, budget)
            });
            match result {
                Ok(explored) if !self.reseed || s.is_some() => break (explored, s),
                // The session was re-established inside: set the sampler and tick again.
                Ok(_) => continue,
                Err(PushOrFail::Refused(why)) => {
                    return Err(RobotFailure::Tick(format!("step {step}: {why}")));
                }
                Err(PushOrFail::Fail(failure)) => return Err(failure),
            }
        };
        self.reseed = false;
        let action = self.finish_tick(step, explored.clone())?;
        // The live model is lent to the check and put back (taken only when a check runs).
        if let (true, Some(state)) = (check, state)
            && let Some(live) = self.live.take()
        {
            self.state.since_check = 0;
            self.check(&live, state, obs, &explored, twin());
            self.live = Some(live);
        }
        Ok(action)
    }

    /// Checks and records a tick's answer: the model that chose it must be the live one.
    fn finish_tick(&mut self, step: u64, explored: Explored) -> Result<Vec<f32>, RobotFailure> {
        if explored.version != self.state.version {
            return Err(RobotFailure::Tick(format!(
                "step {step}: the controller's action was chosen by model {}, the host pushed model {}: \
                 the transition is not stored",
                explored.version, self.state.version
            )));
        }
        self.record_tick(step, &explored)?;
        Ok(explored.action)
    }

    fn record_tick(&mut self, step: u64, explored: &Explored) -> Result<(), RobotFailure> {
        let us = explored.cost as f64 / self.spec.counts_per_us();
        let deadline_us = self.spec.deadline_us.unwrap_or(self.control_period_us);
        let w = &mut self.state.window;
        w.version_first.get_or_insert(explored.version);
        w.version_last = Some(explored.version);
        w.ticks += 1;
        w.tick_us_sum += us;
        w.tick_us_max = w.tick_us_max.max(us);
        w.scored_sum += explored.scored as u64;
        if us > deadline_us {
            w.ticks_missed += 1;
            if self.spec.on_deadline_miss == OnMiss::Stop {
                return Err(RobotFailure::Deadline {
                    step,
                    took_us: us,
                    deadline_us,
                });
            }
            if !self.first_miss_said {
                self.first_miss_said = true;
                eprintln!(
                    "explorer: step {step}: a tick took {us:.0} us, over its {deadline_us:.0} us deadline; \
                     the run goes on (--on-deadline-miss warn) and counts them in metrics.csv's ticks_missed"
                );
            }
        }
        Ok(())
    }

    /// A checked tick: the host's int8 twin must choose the same bits, and the float rule on the
    /// same observation and draws is compared with the int8 choice.
    fn check(
        &mut self,
        live: &[u8],
        state: [u64; 2],
        obs: &[f32],
        explored: &Explored,
        networks: Option<FloatNetworks>,
    ) {
        let w = &mut self.state.window;
        // The twin scores all N; a deadline-limited tick scored fewer, so only whole ticks compare.
        let scored_all = self.spec.deadline_us.is_none();
        let Ok(model) = bex_core::Model::from_bytes(live) else {
            return;
        };
        let Ok((action, chosen)) = host_tick(&model, state, obs) else {
            return;
        };
        if scored_all && !same_bits(&action, &explored.action) {
            w.twin_mismatches += 1;
        }
        let Some(chosen) = chosen else {
            return;
        };
        // The float rule on the same observation and draws: the trainer's networks now
        // (quantisation and the weights' age together), and the ones the live model was
        // quantised from (quantisation alone).
        let same = |networks: &FloatNetworks| {
            let twin = FloatTwin {
                params: model.selection(),
                actor: &networks.actor,
                ensemble: &networks.ensemble,
                obs_mean: &networks.obs_mean,
                obs_std: &networks.obs_std,
            };
            let mut rng = bex_core::Rng::from_state(state).unwrap_or_else(|| bex_core::Rng::new(0));
            twin.tick(obs, &mut rng)
                .ok()
                .map(|float| float.chosen == chosen)
        };
        if let Some(same) = networks.as_ref().and_then(same) {
            w.checks += 1;
            w.same += u64::from(same);
        }
        if let Some(same) = self.pushed.as_ref().and_then(same) {
            w.checks_pushed += 1;
            w.same_pushed += u64::from(same);
        }
    }

    /// An env-unit action of the controller in the policy's `[-1, 1]` (what the buffer stores).
    pub fn to_policy(&self, action: &[f32]) -> Vec<f32> {
        action
            .iter()
            .zip(self.action_map.scale.iter().zip(&self.action_map.bias))
            .map(|(a, (s, b))| ((a - b) / s).clamp(-1.0, 1.0))
            .collect()
    }
}

/// The float networks a checked tick compares the int8 choice with: the trainer's current actor
/// and ensemble, with the ensemble's observation normalisation.
pub struct FloatNetworks {
    pub actor: FloatActor,
    pub ensemble: FloatEnsemble,
    pub obs_mean: Vec<f32>,
    pub obs_std: Vec<f32>,
}

/// Whether `fault` is planned, removing it (each fires once).
fn take_fault(faults: &mut Vec<Fault>, fault: Fault) -> bool {
    let at = faults.iter().position(|f| *f == fault);
    at.map(|at| faults.remove(at)).is_some()
}

enum PushOrFail {
    Refused(String),
    Fail(RobotFailure),
}

fn same_bits(a: &[f32], b: &[f32]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn explorers_parse_and_print_back() {
        for text in ["float", "int8", "pil", "hil:/dev/ttyACM0"] {
            assert_eq!(text.parse::<Explorer>().unwrap().to_string(), text);
        }
        for bad in ["", "hil:", "gpu", "Int8"] {
            assert!(bad.parse::<Explorer>().is_err(), "{bad}");
        }
    }

    #[test]
    fn a_run_continues_on_another_port_but_not_with_other_numbers() {
        let board = RobotSpec::new(Explorer::Hil("/dev/ttyACM0".into()));
        let moved = RobotSpec {
            explorer: Explorer::Hil("/dev/ttyACM1".into()),
            baud: 921_600,
            timeout_ms: 5000,
            ..board.clone()
        };
        assert!(board.same_run(&moved));
        let other = [
            RobotSpec::new(Explorer::Pil),
            RobotSpec {
                push_every: 500,
                ..board.clone()
            },
            RobotSpec {
                deadline_us: Some(20_000.0),
                ..board.clone()
            },
            RobotSpec {
                mcu_mhz: 180.0,
                ..board.clone()
            },
        ];
        for spec in &other {
            assert!(!board.same_run(spec), "{spec:?}");
        }
    }

    #[test]
    fn a_spec_round_trips_through_its_file_and_bad_values_are_refused() {
        let dir = std::env::temp_dir().join(format!("bex-robot-spec-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        assert_eq!(RobotSpec::load(&dir).unwrap(), None);
        let spec = RobotSpec {
            deadline_us: Some(4000.0),
            ..RobotSpec::new(Explorer::Hil("/dev/ttyUSB0".into()))
        };
        spec.save(&dir).unwrap();
        assert_eq!(RobotSpec::load(&dir).unwrap(), Some(spec));
        std::fs::write(dir.join(SPEC_FILE), "explorer = \"gpu\"\n").unwrap();
        let err = RobotSpec::load(&dir).unwrap_err().to_string();
        assert!(err.contains("unknown explorer"), "{err}");
        for bad in [
            RobotSpec {
                push_every: 0,
                ..RobotSpec::new(Explorer::Int8)
            },
            RobotSpec {
                deadline_us: Some(-1.0),
                ..RobotSpec::new(Explorer::Int8)
            },
            RobotSpec::new(Explorer::Float),
        ] {
            assert!(bad.validate().is_err(), "{bad:?}");
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
