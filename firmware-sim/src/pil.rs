//! Processor-in-the-loop: the same controller, cross-compiled for a Cortex-M4F and run under
//! QEMU, answering one `bex_core::pil` frame per control tick over two FIFOs.
//!
//! Owns the host side of the link: finding the tools, building the firmware image for a model,
//! the FIFOs, the QEMU process and the frame exchange. A [`Session`] always leaves the machine
//! as it found it: dropping it (normal end, error, Ctrl-C, panic) stops or kills QEMU and removes
//! the FIFOs. It must never block forever: every wait polls with a deadline, the QEMU process's
//! status and the Ctrl-C flag.

use crate::closed_loop::{Policy, TickFailure};
use crate::error::SimError;
use bex_core::Mode;
use bex_core::pil::{self as wire, Request, Response};
use nix::fcntl::{FcntlArg, OFlag, fcntl};
use nix::poll::{PollFd, PollFlags, PollTimeout, poll};
use nix::sys::stat::Mode as Permissions;
use std::fs::{File, OpenOptions};
use std::io::{ErrorKind, Read, Write};
use std::os::fd::AsFd;
use std::os::unix::fs::OpenOptionsExt;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

/// The QEMU binary the PIL runs on.
pub const QEMU: &str = "qemu-system-arm";
/// The Cortex-M4F Rust target the firmware is built for.
pub const TARGET: &str = "thumbv7em-none-eabihf";
/// The firmware crate, found relative to this crate's sources.
pub const FIRMWARE_CRATE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../core-nostd/firmware");
/// The firmware crate's PIL binary.
pub const FIRMWARE_BIN: &str = "pil";
/// How to install what is missing.
const INSTALL_HINT: &str =
    "install it with `apt-get install qemu-system-arm` (or run scripts/setup.sh)";

/// Longest wait for QEMU to boot the firmware and open its end of the FIFOs.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(30);
/// Longest wait for one response (a bounded tick of a large model is well under a second).
const RESPONSE_TIMEOUT: Duration = Duration::from_secs(60);
/// How often a wait looks at QEMU's status and the Ctrl-C flag.
const POLL_SLICE: Duration = Duration::from_millis(50);

/// The QEMU command line: the machine and timing mode the firmware is written for. With
/// `-icount shift=0` every guest instruction advances virtual time by 1 ns, which is how the
/// firmware counts instructions with SysTick.
pub fn qemu_args(kernel: &Path) -> Vec<std::ffi::OsString> {
    let fixed = [
        "-machine",
        "mps2-an386",
        "-cpu",
        "cortex-m4",
        "-icount",
        "shift=0",
        "-nographic",
        "-monitor",
        "none",
        "-semihosting-config",
        "enable=on,target=native",
        "-kernel",
    ];
    let mut args: Vec<std::ffi::OsString> = fixed.iter().map(Into::into).collect();
    args.push(kernel.into());
    args
}

/// The `pil-uart` firmware under QEMU with its UART0 on a pseudo-terminal: a stand-in for a
/// board on its USB serial port (`--hil`'s tests, and `bex train --explorer hil:` without a
/// board). Killed on drop.
pub struct UartQemu {
    child: Child,
    /// The pseudo-terminal QEMU opened, e.g. `/dev/pts/3`.
    pub pty: String,
}

impl UartQemu {
    /// Starts `image` (a `pil-uart` build) and waits for QEMU to name its pseudo-terminal.
    pub fn start(qemu: &Path, image: &Path) -> Result<Self, SimError> {
        use std::io::BufRead;
        let mut args = qemu_args(image);
        // The UART on a pty instead of the console on stdio.
        args.retain(|a| a != "-nographic");
        let kernel = args.split_off(args.len() - 2);
        args.extend(["-display", "none", "-serial", "pty"].map(Into::into));
        args.extend(kernel);
        let mut child = Command::new(qemu)
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .map_err(|e| SimError::Pil(format!("cannot start {}: {e}", qemu.display())))?;
        let mut line = String::new();
        if let Some(out) = child.stdout.take() {
            let _ = std::io::BufReader::new(out).read_line(&mut line);
        }
        let pty = line
            .split_whitespace()
            .find(|w| w.starts_with("/dev/pts/"))
            .map(str::to_string);
        match pty {
            Some(pty) => Ok(Self { child, pty }),
            None => {
                stop(&mut child);
                Err(SimError::Pil(format!(
                    "QEMU named no pseudo-terminal: {:?}",
                    line.trim()
                )))
            }
        }
    }
}

impl UartQemu {
    /// QEMU's exit status, if it has exited (the UART server exits after `Stop`).
    pub fn try_wait(&mut self) -> std::io::Result<Option<std::process::ExitStatus>> {
        self.child.try_wait()
    }
}

impl Drop for UartQemu {
    fn drop(&mut self) {
        stop(&mut self.child);
    }
}

/// The path of `program` on `PATH`, if it is there.
fn find_on_path(program: &str) -> Option<PathBuf> {
    std::env::split_paths(&std::env::var_os("PATH")?)
        .map(|dir| dir.join(program))
        .find(|p| p.is_file())
}

/// Fails with install instructions when QEMU is not installed.
pub fn check_qemu() -> Result<PathBuf, SimError> {
    find_on_path(QEMU).ok_or_else(|| {
        SimError::PilUnavailable(format!(
            "--pil needs {QEMU}, which is not on PATH: {INSTALL_HINT}"
        ))
    })
}

/// Builds the PIL firmware with `model` embedded (`BEX_MODEL`), in its own target directory,
/// and returns the image's path. Cargo rebuilds only what the model change requires.
pub fn build_firmware(model: &Path) -> Result<PathBuf, SimError> {
    build_image(model, FIRMWARE_BIN)
}

/// Builds binary `bin` of the firmware crate (`pil`, or `pil-uart`, the same server on UART0)
/// with `model` embedded, as [`build_firmware`] does.
pub fn build_image(model: &Path, bin: &str) -> Result<PathBuf, SimError> {
    let crate_dir = Path::new(FIRMWARE_CRATE);
    if !crate_dir.join("Cargo.toml").is_file() {
        return Err(SimError::Pil(format!(
            "the firmware crate is not at {}; pass a prebuilt image with --firmware",
            crate_dir.display()
        )));
    }
    let model = model.canonicalize().map_err(|e| {
        SimError::Pil(format!(
            "cannot resolve the model path {}: {e}",
            model.display()
        ))
    })?;
    let target_dir = crate_dir.join("../../target/firmware");
    // The build embeds the model by path: a copy named by its contents lets an unchanged model
    // reuse the last image (a training run resumed, a test's runs of one architecture and seed).
    let bytes = std::fs::read(&model)
        .map_err(|e| SimError::Pil(format!("cannot read {}: {e}", model.display())))?;
    let stored = target_dir.join("models").join(format!(
        "{:08x}-{}.bexq",
        bex_core::crc::crc32(&bytes),
        bytes.len()
    ));
    if !stored.is_file() {
        std::fs::create_dir_all(target_dir.join("models"))
            .and_then(|()| bex_core::export::write_atomic(&stored, &bytes))
            .map_err(|e| SimError::Pil(format!("cannot write {}: {e}", stored.display())))?;
    }
    let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
    eprintln!(
        "firmware-sim: building the {TARGET} firmware for {}",
        model.display()
    );
    let output = Command::new(cargo)
        // The firmware's .cargo/config.toml (linker script, runner) applies only from its folder.
        .current_dir(crate_dir)
        .args([
            "build",
            "--release",
            "--quiet",
            "--target",
            TARGET,
            "--bin",
            bin,
            "--target-dir",
        ])
        .arg(&target_dir)
        .env("BEX_MODEL", &stored)
        // Host flags (e.g. -C target-cpu=native) must not leak into the Cortex-M build.
        .env_remove("RUSTFLAGS")
        .env_remove("CARGO_ENCODED_RUSTFLAGS")
        .env_remove("CARGO_BUILD_TARGET")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .output()
        .map_err(|e| SimError::Pil(format!("cannot run cargo to build the firmware: {e}")))?;
    if !output.status.success() {
        let stderr = String::from_utf8_lossy(&output.stderr);
        if stderr.contains("target may not be installed")
            || stderr.contains("can't find crate for `core`")
        {
            return Err(SimError::PilUnavailable(format!(
                "the Rust target {TARGET} is not installed: run `rustup target add {TARGET}` (or scripts/setup.sh)"
            )));
        }
        return Err(SimError::Pil(format!(
            "building the firmware failed:\n{}",
            tail(&stderr, 30)
        )));
    }
    let image = target_dir.join(TARGET).join("release").join(bin);
    if image.is_file() {
        Ok(image)
    } else {
        Err(SimError::Pil(format!(
            "cargo built the firmware but {} is missing",
            image.display()
        )))
    }
}

/// The last `lines` lines of `text`.
fn tail(text: &str, lines: usize) -> String {
    let all: Vec<&str> = text.lines().collect();
    all[all.len().saturating_sub(lines)..].join("\n")
}

/// What an error code from the firmware means (`bex_core::Error::code`, `pil::FRAME_ERROR`).
pub fn describe_firmware_error(code: u8) -> &'static str {
    match code {
        1 => "invalid weights file",
        2 => "model exceeds the firmware's capacities",
        3 => "wrong observation length",
        4 => "non-finite observation",
        5 => "bounded mode needs the ensemble",
        6 => "selection failed",
        wire::FRAME_ERROR => "the firmware could not decode a frame",
        wire::UPLOAD_TOO_LARGE => "the model is larger than the firmware's RAM slot",
        wire::UPLOAD_OUT_OF_ORDER => "an upload chunk arrived out of order",
        wire::UPLOAD_INCOMPLETE => "the upload was committed before all of it arrived",
        wire::UPLOAD_CRC => "the uploaded bytes fail their CRC (corrupted on the link)",
        wire::UPLOAD_DIMS => "the uploaded model's dims differ from the session's",
        wire::BAD_RNG_STATE => "the all-zero sampler state",
        _ => "unknown error",
    }
}

/// A running firmware under QEMU and the two FIFOs to it.
pub struct Session {
    child: Child,
    dir: PathBuf,
    requests: File,
    responses: File,
    /// True once the firmware has written anything (before, an empty read means "not yet").
    connected: bool,
    frame: Vec<u8>,
    mode: Mode,
    obs_dim: usize,
    action_dim: usize,
}

impl Session {
    /// Starts `image` under QEMU in a fresh private folder holding the FIFOs, and waits until
    /// the firmware has opened them. Its ticks use `mode`.
    pub fn start(
        qemu: &Path,
        image: &Path,
        mode: Mode,
        obs_dim: usize,
        action_dim: usize,
    ) -> Result<Self, SimError> {
        static SESSIONS: AtomicU32 = AtomicU32::new(0);
        let dir = std::env::temp_dir().join(format!(
            "bex-pil-{}-{}",
            std::process::id(),
            SESSIONS.fetch_add(1, Ordering::Relaxed)
        ));
        let io = |what: &str, e: &dyn std::fmt::Display| SimError::Pil(format!("{what}: {e}"));
        std::fs::create_dir(&dir)
            .map_err(|e| io(&format!("cannot create {}", dir.display()), &e))?;
        // From here on the folder is removed on every path, by `Cleanup` or by `Session::drop`.
        let cleanup = Cleanup(Some(dir));
        let dir = cleanup.path().to_path_buf();
        // A private copy: a concurrent build for another model cannot swap the image under us.
        let kernel = dir.join("pil.elf");
        std::fs::copy(image, &kernel)
            .map_err(|e| io(&format!("cannot read the firmware {}", image.display()), &e))?;
        for name in [wire::OBS_PATH, wire::ACT_PATH] {
            nix::unistd::mkfifo(&dir.join(name), Permissions::S_IRUSR | Permissions::S_IWUSR)
                .map_err(|e| io(&format!("cannot create the FIFO {name}"), &e))?;
        }
        let log =
            File::create(dir.join("qemu.log")).map_err(|e| io("cannot create the QEMU log", &e))?;
        let log_err = log
            .try_clone()
            .map_err(|e| io("cannot create the QEMU log", &e))?;
        let mut child = Command::new(qemu)
            .args(qemu_args(&kernel))
            .current_dir(&dir)
            // Its own process group: Ctrl-C reaches firmware-sim, which then stops QEMU itself.
            .process_group(0)
            .stdin(Stdio::null())
            .stdout(log)
            .stderr(log_err)
            .spawn()
            .map_err(|e| io(&format!("cannot start {}", qemu.display()), &e))?;
        let requests = match open_requests(&mut child, &dir) {
            Ok(file) => file,
            Err(e) => {
                stop(&mut child);
                return Err(e);
            }
        };
        // Non-blocking, so every read can be bounded by a deadline; opening it cannot block.
        let responses = OpenOptions::new()
            .read(true)
            .custom_flags(libc::O_NONBLOCK)
            .open(dir.join(wire::ACT_PATH));
        let responses = match responses {
            Ok(file) => file,
            Err(e) => {
                stop(&mut child);
                return Err(io("cannot open the response FIFO", &e));
            }
        };
        let mut session = Self {
            child,
            dir: cleanup.disarm(),
            requests,
            responses,
            connected: false,
            frame: vec![0; 4 + wire::MAX_FRAME],
            mode,
            obs_dim,
            action_dim,
        };
        session.reset(0)?;
        Ok(session)
    }

    /// Sends one request and, unless it is `Stop`, returns the firmware's response.
    fn exchange(&mut self, request: &Request) -> Result<Response, SimError> {
        self.send(request)?;
        self.receive()
    }

    /// Sends one request without waiting for its answer.
    fn send(&mut self, request: &Request) -> Result<(), SimError> {
        let len = wire::encode(request, &mut self.frame)
            .map_err(|e| SimError::Pil(format!("cannot encode: {e}")))?;
        if let Err(e) = self.requests.write_all(&self.frame[..len]) {
            return Err(self.failure(&format!("cannot send to the firmware ({e})")));
        }
        Ok(())
    }

    /// The answer to the oldest request not yet answered.
    fn receive(&mut self) -> Result<Response, SimError> {
        let deadline = Instant::now() + RESPONSE_TIMEOUT;
        let mut prefix = [0u8; 4];
        self.read_exact(&mut prefix, deadline)?;
        let body = wire::body_len(prefix)
            .map_err(|e| self.failure(&format!("bad frame from the firmware: {e}")))?;
        let mut buf = vec![0u8; body];
        self.read_exact(&mut buf, deadline)?;
        wire::decode(&buf).map_err(|e| self.failure(&format!("bad frame from the firmware: {e}")))
    }

    fn read_exact(&mut self, buf: &mut [u8], deadline: Instant) -> Result<(), SimError> {
        let mut filled = 0;
        while filled < buf.len() {
            match self.responses.read(&mut buf[filled..]) {
                Ok(0) if self.connected => {
                    return Err(self.failure("the firmware closed its response FIFO"));
                }
                // No writer yet: the firmware has not opened its end.
                Ok(0) => self.wait(deadline, Some(Duration::from_millis(1)))?,
                Ok(n) => {
                    self.connected = true;
                    filled += n;
                }
                Err(e) if e.kind() == ErrorKind::WouldBlock => self.wait(deadline, None)?,
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(e) => return Err(self.failure(&format!("cannot read from the firmware ({e})"))),
            }
        }
        Ok(())
    }

    /// Waits until the response FIFO is readable (or `sleep` passes), failing on Ctrl-C, on
    /// QEMU's exit and at `deadline`.
    fn wait(&mut self, deadline: Instant, sleep: Option<Duration>) -> Result<(), SimError> {
        if crate::interrupted() {
            return Err(SimError::Interrupted);
        }
        if let Ok(Some(status)) = self.child.try_wait() {
            return Err(self.failure(&format!("QEMU exited ({status})")));
        }
        let now = Instant::now();
        if now >= deadline {
            return Err(self.failure("the firmware did not answer in time"));
        }
        let slice = (deadline - now).min(POLL_SLICE);
        if let Some(sleep) = sleep {
            std::thread::sleep(sleep.min(slice));
            return Ok(());
        }
        let mut fds = [PollFd::new(self.responses.as_fd(), PollFlags::POLLIN)];
        let millis = u16::try_from(slice.as_millis()).unwrap_or(u16::MAX);
        match poll(&mut fds, PollTimeout::from(millis.max(1))) {
            Ok(_) | Err(nix::errno::Errno::EINTR) => Ok(()),
            Err(e) => Err(self.failure(&format!("cannot wait for the firmware ({e})"))),
        }
    }

    /// An error describing a broken link, with the end of QEMU's output.
    fn failure(&self, what: &str) -> SimError {
        let log = std::fs::read_to_string(self.dir.join("qemu.log")).unwrap_or_default();
        let log = tail(log.trim(), 15);
        if log.is_empty() {
            SimError::Pil(what.to_string())
        } else {
            SimError::Pil(format!("{what}; QEMU's last output:\n{log}"))
        }
    }
}

impl Policy for Session {
    fn reset(&mut self, seed: u64) -> Result<(), SimError> {
        match self.exchange(&Request::Reset { seed })? {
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
            } => Err(SimError::Pil(format!(
                "the firmware embeds a model with {obs_dim} observations and {action_dim} actions, \
                 not {} and {}: it was built for another model",
                self.obs_dim, self.action_dim
            ))),
            other => Err(SimError::Pil(format!(
                "unexpected answer to Reset: {other:?}"
            ))),
        }
    }

    fn act(&mut self, obs: &[f32], action: &mut Vec<f32>) -> Result<u64, TickFailure> {
        let obs = heapless::Vec::from_slice(obs).map_err(|()| {
            TickFailure::Sim(SimError::Pil(format!(
                "{} observations exceed a frame",
                obs.len()
            )))
        })?;
        match self
            .exchange(&Request::Tick {
                mode: self.mode,
                obs,
            })
            .map_err(TickFailure::Sim)?
        {
            Response::Action {
                action: chosen,
                instructions,
            } => {
                action.clear();
                action.extend_from_slice(&chosen);
                Ok(instructions)
            }
            Response::Error { code } => Err(TickFailure::Sim(SimError::Pil(format!(
                "the firmware rejected the tick: error {code} ({})",
                describe_firmware_error(code)
            )))),
            other => Err(TickFailure::Sim(SimError::Pil(format!(
                "unexpected answer to Tick: {other:?}"
            )))),
        }
    }
}

impl crate::robot::Wire for Session {
    fn send(&mut self, request: &Request) -> Result<(), SimError> {
        Session::send(self, request)
    }

    fn receive(&mut self) -> Result<Response, SimError> {
        Session::receive(self)
    }

    fn name(&self) -> String {
        "the emulated Cortex-M4 (QEMU)".into()
    }

    fn inject(&mut self, bytes: &[u8]) -> Result<(), SimError> {
        self.requests
            .write_all(bytes)
            .map_err(|e| self.failure(&format!("cannot send to the firmware ({e})")))
    }

    fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for Session {
    fn drop(&mut self) {
        // A polite stop lets QEMU exit by itself; a dead or wedged one is killed below.
        if let Ok(len) = wire::encode(&Request::Stop, &mut self.frame) {
            let _ = self.requests.write_all(&self.frame[..len]);
        }
        let give_up = Instant::now() + Duration::from_secs(2);
        while Instant::now() < give_up {
            if let Ok(Some(_)) = self.child.try_wait() {
                break;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        stop(&mut self.child);
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// Kills `child` if it still runs and reaps it.
fn stop(child: &mut Child) {
    if let Ok(None) = child.try_wait() {
        let _ = child.kill();
    }
    let _ = child.wait();
}

/// Removes the session folder on drop unless disarmed (the session then owns the folder).
struct Cleanup(Option<PathBuf>);

impl Cleanup {
    fn path(&self) -> &Path {
        self.0.as_deref().unwrap_or(Path::new(""))
    }

    fn disarm(mut self) -> PathBuf {
        self.0.take().unwrap_or_default()
    }
}

impl Drop for Cleanup {
    fn drop(&mut self) {
        if let Some(dir) = &self.0 {
            let _ = std::fs::remove_dir_all(dir);
        }
    }
}

/// Opens the request FIFO for writing once the firmware has opened it for reading. A FIFO's
/// write end cannot be opened non-blocking before a reader exists (ENXIO), which is what lets
/// this wait be bounded; afterwards the file is made blocking again (frames are small).
fn open_requests(child: &mut Child, dir: &Path) -> Result<File, SimError> {
    let path = dir.join(wire::OBS_PATH);
    let deadline = Instant::now() + CONNECT_TIMEOUT;
    loop {
        match OpenOptions::new()
            .write(true)
            .custom_flags(libc::O_NONBLOCK)
            .open(&path)
        {
            Ok(file) => {
                fcntl(&file, FcntlArg::F_SETFL(OFlag::empty())).map_err(|e| {
                    SimError::Pil(format!("cannot configure the request FIFO: {e}"))
                })?;
                return Ok(file);
            }
            Err(e) if e.raw_os_error() == Some(libc::ENXIO) => {}
            Err(e) => return Err(SimError::Pil(format!("cannot open the request FIFO: {e}"))),
        }
        if crate::interrupted() {
            return Err(SimError::Interrupted);
        }
        if let Ok(Some(status)) = child.try_wait() {
            let log = std::fs::read_to_string(dir.join("qemu.log")).unwrap_or_default();
            return Err(SimError::Pil(format!(
                "QEMU exited ({status}) before the firmware opened its FIFOs:\n{}",
                tail(log.trim(), 15)
            )));
        }
        if Instant::now() >= deadline {
            return Err(SimError::Pil(format!(
                "the firmware did not open {} within {} s",
                wire::OBS_PATH,
                CONNECT_TIMEOUT.as_secs()
            )));
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}
