//! Hardware-in-the-loop: the closed loop against MuJoCo with the controller running on a real
//! board (or anything else serving `bex_core::pil` frames on a serial line), one frame each way
//! per control tick.
//!
//! Owns the serial port (opening it exclusively, raw mode, line rate), the frame exchange with a
//! deadline per answer, and what the board's answers mean: its cycle count per tick and the
//! host-measured round trip. It must never block past the answer timeout, and it must tell the
//! user which tick failed and why: no answer in time ([`SimError::HilTimeout`]), bytes that are
//! not a frame ([`SimError::HilFrame`]), a device that is missing, busy or gone
//! ([`SimError::SerialDevice`]).

use crate::closed_loop::{Episode, Policy, TickFailure};
use crate::error::SimError;
use crate::report::HilSummary;
use bex_core::Mode;
use bex_core::pil::{self as wire, Request, Response};
use nix::errno::Errno;
use nix::fcntl::{Flock, FlockArg};
use nix::poll::{PollFd, PollFlags, PollTimeout, poll};
use nix::sys::termios::{self, BaudRate, ControlFlags, FlushArg, SetArg, SpecialCharacterIndices};
use std::fs::{File, OpenOptions};
use std::io::{ErrorKind, Read, Write};
use std::os::fd::{AsFd, AsRawFd};
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// The line rate the board firmware uses unless built with another `BEX_BAUD`.
pub const DEFAULT_BAUD: u32 = 115_200;
/// How often a wait looks at the Ctrl-C flag.
const POLL_SLICE: Duration = Duration::from_millis(50);

/// The line rates a serial port can be set to (termios's fixed set).
const RATES: [(u32, BaudRate); 17] = [
    (9_600, BaudRate::B9600),
    (19_200, BaudRate::B19200),
    (38_400, BaudRate::B38400),
    (57_600, BaudRate::B57600),
    (115_200, BaudRate::B115200),
    (230_400, BaudRate::B230400),
    (460_800, BaudRate::B460800),
    (500_000, BaudRate::B500000),
    (576_000, BaudRate::B576000),
    (921_600, BaudRate::B921600),
    (1_000_000, BaudRate::B1000000),
    (1_152_000, BaudRate::B1152000),
    (1_500_000, BaudRate::B1500000),
    (2_000_000, BaudRate::B2000000),
    (2_500_000, BaudRate::B2500000),
    (3_000_000, BaudRate::B3000000),
    (4_000_000, BaudRate::B4000000),
];

/// `--baud`'s parser: one of the rates termios can set.
pub fn parse_baud(text: &str) -> Result<u32, String> {
    let rate: u32 = text
        .parse()
        .map_err(|_| format!("{text:?} is not a number of baud"))?;
    if RATES.iter().any(|&(r, _)| r == rate) {
        Ok(rate)
    } else {
        let all: Vec<String> = RATES.iter().map(|(r, _)| r.to_string()).collect();
        Err(format!(
            "{rate} baud cannot be set on a serial port; use one of {}",
            all.join(", ")
        ))
    }
}

/// Opens `path` as the board's serial port: exclusively (a second firmware-sim or a terminal
/// program on the same port would steal bytes), raw 8N1 at `baud`, input and output flushed.
pub fn open_port(path: &Path, baud: u32) -> Result<Flock<File>, SimError> {
    let shown = path.display();
    let device = |message: String| SimError::SerialDevice(message);
    let file = OpenOptions::new()
        .read(true)
        .write(true)
        .custom_flags(libc::O_NOCTTY | libc::O_NONBLOCK)
        .open(path)
        .map_err(|e| match e.raw_os_error() {
            Some(libc::ENOENT) | Some(libc::ENXIO) | Some(libc::ENODEV) => device(format!(
                "no serial device at {shown}: is the board plugged in? (`ls /dev/ttyACM* /dev/ttyUSB*` lists the candidates)"
            )),
            Some(libc::EBUSY) => device(busy(&shown.to_string())),
            Some(libc::EACCES) | Some(libc::EPERM) => device(format!(
                "no permission to open {shown}: add yourself to its group (`sudo usermod -aG dialout $USER`, then log in again)"
            )),
            _ => device(format!("cannot open the serial device {shown}: {e}")),
        })?;
    let file = Flock::lock(file, FlockArg::LockExclusiveNonblock).map_err(|(_, errno)| {
        if errno == Errno::EWOULDBLOCK {
            device(busy(&shown.to_string()))
        } else {
            device(format!("cannot lock the serial device {shown}: {errno}"))
        }
    })?;
    // Other programs that honour TIOCEXCL (terminal programs do) cannot open it while we run.
    // SAFETY: TIOCEXCL takes no argument and acts only on this open descriptor.
    unsafe { libc::ioctl(file.as_raw_fd(), libc::TIOCEXCL) };
    let not_serial = |e: Errno| device(format!("{shown} is not a serial port ({e})"));
    let mut tty = termios::tcgetattr(file.as_fd()).map_err(not_serial)?;
    termios::cfmakeraw(&mut tty);
    let rate = RATES
        .iter()
        .find(|&&(r, _)| r == baud)
        .map(|&(_, b)| b)
        .ok_or_else(|| device(parse_baud(&baud.to_string()).unwrap_err()))?;
    termios::cfsetspeed(&mut tty, rate).map_err(not_serial)?;
    tty.control_flags |= ControlFlags::CLOCAL | ControlFlags::CREAD;
    tty.control_flags &= !(ControlFlags::CSTOPB | ControlFlags::PARENB | ControlFlags::CRTSCTS);
    tty.control_chars[SpecialCharacterIndices::VMIN as usize] = 0;
    tty.control_chars[SpecialCharacterIndices::VTIME as usize] = 0;
    termios::tcsetattr(file.as_fd(), SetArg::TCSANOW, &tty).map_err(not_serial)?;
    // Bytes from before this session (a late answer to a previous run) are not ours.
    termios::tcflush(file.as_fd(), FlushArg::TCIOFLUSH).map_err(not_serial)?;
    Ok(file)
}

fn busy(path: &str) -> String {
    format!(
        "the serial device {path} is busy: another program has it open (a serial terminal such as screen or \
         minicom, probe-rs attached to it, another firmware-sim); close it and run again"
    )
}

/// Where in the run an exchange happened, for messages.
#[derive(Clone, Copy, Debug)]
enum Stage {
    /// The handshake before episode `episode`.
    Reset { episode: usize },
    /// Tick `tick` of episode `episode`.
    Tick { episode: usize, tick: usize },
    /// A training session's request.
    Session { request: &'static str },
}

impl std::fmt::Display for Stage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Reset { episode } => write!(f, "Reset before episode {episode}"),
            Self::Tick { episode, tick } => write!(f, "tick {tick} of episode {episode}"),
            Self::Session { request } => write!(f, "{request}"),
        }
    }
}

/// A board on a serial port, as a closed-loop [`Policy`]: each tick's cost is the board's own
/// count (core cycles; instructions when the "board" is QEMU); the round trip each tick took,
/// as the host saw it, is kept alongside.
pub struct Board {
    port: Flock<File>,
    path: PathBuf,
    timeout: Duration,
    frame: Vec<u8>,
    mode: Mode,
    obs_dim: usize,
    action_dim: usize,
    /// Episodes started (the next Reset starts episode `episodes`).
    episodes: usize,
    tick: usize,
    /// Host-measured request-to-answer time of every tick, microseconds.
    pub round_trips_us: Vec<f64>,
}

impl Board {
    /// Opens `path` at `baud` and checks that the board answers and embeds a model of these
    /// dims. Every answer must arrive within `timeout`.
    pub fn connect(
        path: &Path,
        baud: u32,
        timeout: Duration,
        mode: Mode,
        obs_dim: usize,
        action_dim: usize,
    ) -> Result<Self, SimError> {
        let mut board = Self {
            port: open_port(path, baud)?,
            path: path.to_path_buf(),
            timeout,
            frame: vec![0; 4 + wire::MAX_FRAME],
            mode,
            obs_dim,
            action_dim,
            episodes: 0,
            tick: 0,
            round_trips_us: Vec::new(),
        };
        board.handshake(0, Stage::Reset { episode: 0 })?;
        Ok(board)
    }

    fn handshake(&mut self, seed: u64, stage: Stage) -> Result<(), SimError> {
        match self.exchange(&Request::Reset { seed }, stage)? {
            Response::Ready {
                obs_dim,
                action_dim,
            } if usize::from(obs_dim) == self.obs_dim
                && usize::from(action_dim) == self.action_dim =>
            {
                Ok(())
            }
            Response::Ready {
                obs_dim,
                action_dim,
            } => Err(SimError::Hil(format!(
                "the board on {} embeds a model with {obs_dim} observations and {action_dim} actions, not {} \
                 and {}: flash it with this model (BEX_MODEL=<file> cargo run --release in core-nostd/board-stm32f4)",
                self.path.display(),
                self.obs_dim,
                self.action_dim
            ))),
            other => Err(self.unexpected(stage, &other)),
        }
    }

    fn unexpected(&self, stage: Stage, response: &Response) -> SimError {
        match response {
            Response::Error {
                code: wire::FRAME_ERROR,
            } => SimError::HilFrame {
                at: stage.to_string(),
                detail: "the board could not decode the request (line noise, or a baud rate other than the \
                         firmware's)"
                    .into(),
            },
            Response::Error { code } => SimError::Hil(format!(
                "the board rejected {stage}: error {code} ({})",
                crate::pil::describe_firmware_error(*code)
            )),
            other => SimError::HilFrame {
                at: stage.to_string(),
                detail: format!("the answer is not one to this request: {other:?}"),
            },
        }
    }

    /// Sends `request` and reads the board's answer.
    fn exchange(&mut self, request: &Request, stage: Stage) -> Result<Response, SimError> {
        self.send(request, stage)?;
        self.receive(stage)
    }

    /// Sends one request without waiting for its answer.
    fn send(&mut self, request: &Request, stage: Stage) -> Result<(), SimError> {
        let len = wire::encode(request, &mut self.frame)
            .map_err(|e| SimError::Hil(format!("cannot encode {stage}: {e}")))?;
        let deadline = Instant::now() + self.timeout;
        let mut sent = 0;
        while sent < len {
            match self.port.write(&self.frame[sent..len]) {
                Ok(n) => sent += n,
                Err(e) if e.kind() == ErrorKind::WouldBlock => {
                    self.wait(PollFlags::POLLOUT, deadline, stage)?
                }
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(e) => return Err(self.lost(&e.to_string())),
            }
        }
        Ok(())
    }

    /// The answer to the oldest request not yet answered, within the timeout.
    fn receive(&mut self, stage: Stage) -> Result<Response, SimError> {
        let deadline = Instant::now() + self.timeout;
        let mut prefix = [0u8; 4];
        self.read_exact(&mut prefix, deadline, stage)?;
        let body = wire::body_len(prefix).map_err(|e| SimError::HilFrame {
            at: stage.to_string(),
            detail: format!("{e} (prefix {prefix:02x?})"),
        })?;
        let mut buf = vec![0u8; body];
        self.read_exact(&mut buf, deadline, stage)?;
        wire::decode(&buf).map_err(|e| SimError::HilFrame {
            at: stage.to_string(),
            detail: e.to_string(),
        })
    }

    fn read_exact(
        &mut self,
        buf: &mut [u8],
        deadline: Instant,
        stage: Stage,
    ) -> Result<(), SimError> {
        let mut filled = 0;
        while filled < buf.len() {
            match self.port.read(&mut buf[filled..]) {
                Ok(0) => self.wait(PollFlags::POLLIN, deadline, stage)?,
                Ok(n) => filled += n,
                Err(e) if e.kind() == ErrorKind::WouldBlock => {
                    self.wait(PollFlags::POLLIN, deadline, stage)?
                }
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(e) => return Err(self.lost(&e.to_string())),
            }
        }
        Ok(())
    }

    /// Waits until the port is ready for `events`, failing on Ctrl-C, a hang-up and `deadline`.
    fn wait(&self, events: PollFlags, deadline: Instant, stage: Stage) -> Result<(), SimError> {
        if crate::interrupted() {
            return Err(SimError::Interrupted);
        }
        let now = Instant::now();
        if now >= deadline {
            return Err(SimError::HilTimeout {
                at: stage.to_string(),
                timeout_ms: self.timeout.as_millis() as u64,
            });
        }
        let slice = (deadline - now).min(POLL_SLICE);
        let mut fds = [PollFd::new(self.port.as_fd(), events)];
        let millis = u16::try_from(slice.as_millis()).unwrap_or(u16::MAX).max(1);
        match poll(&mut fds, PollTimeout::from(millis)) {
            Ok(_) | Err(Errno::EINTR) => {}
            Err(e) => return Err(self.lost(&e.to_string())),
        }
        let revents = fds[0].revents().unwrap_or(PollFlags::empty());
        if revents.intersects(PollFlags::POLLHUP | PollFlags::POLLERR | PollFlags::POLLNVAL)
            && !revents.contains(PollFlags::POLLIN)
        {
            return Err(self.lost("hung up"));
        }
        Ok(())
    }

    fn lost(&self, why: &str) -> SimError {
        SimError::SerialDevice(format!(
            "lost the serial device {} ({why}): was the board unplugged or reset?",
            self.path.display()
        ))
    }
}

impl Policy for Board {
    fn reset(&mut self, seed: u64) -> Result<(), SimError> {
        let stage = Stage::Reset {
            episode: self.episodes,
        };
        self.handshake(seed, stage)?;
        self.episodes += 1;
        self.tick = 0;
        Ok(())
    }

    fn act(&mut self, obs: &[f32], action: &mut Vec<f32>) -> Result<u64, TickFailure> {
        let stage = Stage::Tick {
            episode: self.episodes.saturating_sub(1),
            tick: self.tick,
        };
        let request = Request::tick(self.mode, obs)
            .map_err(|e| TickFailure::Sim(SimError::Hil(format!("{stage}: {e}"))))?;
        let start = Instant::now();
        let response = self.exchange(&request, stage).map_err(TickFailure::Sim)?;
        let round_trip = start.elapsed();
        self.tick += 1;
        match response {
            Response::Action {
                action: chosen,
                instructions,
            } if chosen.len() == self.action_dim => {
                self.round_trips_us.push(round_trip.as_secs_f64() * 1e6);
                action.clear();
                action.extend_from_slice(&chosen);
                Ok(instructions)
            }
            other => Err(TickFailure::Sim(self.unexpected(stage, &other))),
        }
    }
}

/// A request's name, for messages.
fn request_name(request: &Request) -> &'static str {
    match request {
        Request::Tick { .. } => "Tick",
        Request::Stop => "Stop",
        Request::Reset { .. } => "Reset",
        Request::Hello => "Hello",
        Request::Begin { .. } => "Begin",
        Request::Chunk { .. } => "Chunk",
        Request::Commit { .. } => "Commit",
        Request::SetRng { .. } => "SetRng",
        Request::Explore { .. } => "Explore",
    }
}

impl crate::robot::Wire for Board {
    fn send(&mut self, request: &Request) -> Result<(), SimError> {
        let stage = Stage::Session {
            request: request_name(request),
        };
        Board::send(self, request, stage)
    }

    fn receive(&mut self) -> Result<Response, SimError> {
        Board::receive(
            self,
            Stage::Session {
                request: "the last request",
            },
        )
    }

    fn name(&self) -> String {
        format!("the board on {}", self.path.display())
    }

    fn inject(&mut self, bytes: &[u8]) -> Result<(), SimError> {
        self.port
            .write_all(bytes)
            .map_err(|e| self.lost(&e.to_string()))
    }

    fn kill(&mut self) {
        // A host cannot reset a board over its data line; closing our end is the nearest fault.
        let _ = termios::tcflush(self.port.as_fd(), FlushArg::TCIOFLUSH);
    }
}

impl Drop for Board {
    fn drop(&mut self) {
        // Ends the board's session (it then waits for the next one); no answer is due.
        if let Ok(len) = wire::encode(&Request::Stop, &mut self.frame) {
            let _ = self.port.write_all(&self.frame[..len]);
            let _ = termios::tcdrain(self.port.as_fd());
        }
    }
}

/// What `--hil` needs from the command line.
#[derive(Clone, Debug)]
pub struct HilOptions {
    /// The serial device.
    pub device: PathBuf,
    /// Its line rate.
    pub baud: u32,
    /// Longest wait for one answer.
    pub timeout: Duration,
    /// The board's core clock, MHz (its counts are cycles of it).
    pub mcu_mhz: f64,
}

impl HilOptions {
    /// The options of `--hil`, if it was given.
    pub fn from_args(args: &crate::Args) -> Option<Self> {
        Some(Self {
            device: args.hil.clone()?,
            baud: args.baud,
            timeout: Duration::from_millis(args.hil_timeout_ms),
            mcu_mhz: args.mcu_mhz,
        })
    }
}

/// Runs the episodes of `setup` with the controller on the board and compares them with the
/// `native` run of the same seeds: the [`HilSummary`] of the report.
pub(crate) fn run(
    options: &HilOptions,
    setup: &mut crate::Setup,
    native: &[Episode],
) -> Result<HilSummary, SimError> {
    let info = setup.task.info();
    let mut board = Board::connect(
        &options.device,
        options.baud,
        options.timeout,
        setup.mode,
        info.obs_dim,
        info.action_dim,
    )?;
    let runs = setup.run_all(&mut board)?;
    let round_trips = std::mem::take(&mut board.round_trips_us);
    drop(board);
    let cycles: Vec<f64> = runs
        .iter()
        .flat_map(|e| e.costs.iter().map(|&c| c as f64))
        .collect();
    let board_us: Vec<f64> = cycles.iter().map(|c| c / options.mcu_mhz).collect();
    Ok(HilSummary {
        device: options.device.display().to_string(),
        baud: options.baud,
        mcu_mhz: options.mcu_mhz,
        cycles: crate::summary(&cycles),
        board_us: crate::summary(&board_us),
        round_trip_us: crate::summary(&round_trips),
        missed_ticks: setup.missed(&board_us),
        round_trips_over_deadline: setup.missed(&round_trips),
        returns: runs.iter().map(|e| e.ret).collect(),
        action_mismatches: native
            .iter()
            .zip(&runs)
            .map(|(a, b)| crate::mismatches(&a.actions, &b.actions))
            .sum(),
        returns_equal: native
            .iter()
            .zip(&runs)
            .all(|(a, b)| a.ret == b.ret && a.steps == b.steps),
    })
}
