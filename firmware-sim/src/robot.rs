//! The host's end of a training session with a controller: observations go out, the
//! controller's bounded choices come back, and fresh weights go out without stopping it.
//!
//! Owns the session over any [`Wire`] (the emulated Cortex-M4's FIFOs, a board's serial line,
//! or [`InProcess`], the same server on a thread of this process): the `Hello` and the capacity
//! check, pushes in [`bex_core::pil::MAX_CHUNK`] pieces, the sampler's state, exploration ticks,
//! and what each answer means. It knows nothing of training: the trainer decides when to push
//! and what to do when a session breaks ([`RobotError::Link`] means a new session may work).
//! The protocol itself is [`bex_core::pil`]'s.

use crate::error::SimError;
use crate::pil::describe_firmware_error;
use bex_core::pil::serve::{self, Clock, Link, LinkError};
use bex_core::pil::{self as wire, Hello, Request, Response};
use bex_core::{HostController, Model};
use std::io::{Read, Write};
use std::os::unix::net::UnixStream;
use std::time::{Duration, Instant};

/// A link that answers each request with one response: the transport of a session.
pub trait Wire: Send {
    /// Sends `request` without waiting for its answer (requests are answered in order).
    fn send(&mut self, request: &Request) -> Result<(), SimError>;
    /// The answer to the oldest request not yet answered.
    fn receive(&mut self) -> Result<Response, SimError>;
    /// Sends `request` and returns its answer (none is due to `Stop`: the wire closes).
    fn exchange(&mut self, request: &Request) -> Result<Response, SimError> {
        self.send(request)?;
        if matches!(request, Request::Stop) {
            return Ok(Response::Ready {
                obs_dim: 0,
                action_dim: 0,
            });
        }
        self.receive()
    }
    /// What is at the other end, for messages.
    fn name(&self) -> String;
    /// Writes `bytes` as they are (fault tests: a garbled frame).
    fn inject(&mut self, bytes: &[u8]) -> Result<(), SimError>;
    /// Makes the far end die now, as a crash or an unplugged cable would (fault tests).
    fn kill(&mut self);
}

/// Why a session request failed.
#[derive(Debug, thiserror::Error)]
pub enum RobotError {
    /// The link or the far end failed (closed, timed out, garbled, exited): this session is
    /// over; a new one may work.
    #[error(transparent)]
    Link(SimError),
    /// The controller answered the request with an error.
    #[error("{wire} refused {request}: error {code} ({})", describe_firmware_error(*code))]
    Refused {
        /// Who refused.
        wire: String,
        /// Which request.
        request: &'static str,
        /// `Response::Error`'s code.
        code: u8,
    },
    /// The model cannot run on this controller, with the numbers.
    #[error("{0}")]
    DoesNotFit(String),
    /// The answer is not one to the request.
    #[error("{wire} answered {request} with {answer}")]
    Protocol {
        /// Who answered.
        wire: String,
        /// Which request.
        request: &'static str,
        /// What came back.
        answer: String,
    },
}

impl RobotError {
    /// The `Response::Error` code of a refusal.
    pub fn refusal(&self) -> Option<u8> {
        match self {
            Self::Refused { code, .. } => Some(*code),
            _ => None,
        }
    }
}

/// One exploration tick's answer.
#[derive(Clone, Debug, PartialEq)]
pub struct Explored {
    /// Action in env units.
    pub action: Vec<f32>,
    /// The controller clock's count over the tick (instructions under QEMU, cycles on a board,
    /// nanoseconds in process).
    pub cost: u64,
    /// Candidates scored, `N'`.
    pub scored: usize,
    /// The version of the model that chose it.
    pub version: u32,
}

/// What one push cost.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pushed {
    /// The model file's length.
    pub file_bytes: usize,
    /// Every byte the push put on the wire, frames and prefixes included (what a serial line
    /// carries, for its time at a baud rate).
    pub wire_bytes: usize,
    /// Wall time from `Begin` to `Committed`.
    pub seconds: f64,
}

/// Seconds `bytes` take on an 8N1 serial line at `baud` (10 bits a byte).
pub fn serial_seconds(bytes: usize, baud: u32) -> f64 {
    bytes as f64 * 10.0 / f64::from(baud)
}

/// A training session with one controller.
pub struct Robot {
    wire: Box<dyn Wire>,
    hello: Hello,
}

impl Robot {
    /// Opens a session on `wire`: asks its capacities and checks that its live model has the
    /// task's dims (a push must keep them).
    pub fn open(
        mut wire: Box<dyn Wire>,
        obs_dim: usize,
        action_dim: usize,
    ) -> Result<Self, RobotError> {
        let hello = match wire.exchange(&Request::Hello).map_err(RobotError::Link)? {
            Response::Hello(hello) => hello,
            other => return Err(protocol(&*wire, "Hello", &other)),
        };
        let robot = Self { wire, hello };
        if (usize::from(hello.obs_dim), usize::from(hello.action_dim)) != (obs_dim, action_dim) {
            return Err(RobotError::DoesNotFit(format!(
                "{} runs a model with {} observations and {} actions, the task has {obs_dim} and \
                 {action_dim}: give it a model of this task (any `bex export` of a run of it)",
                robot.wire.name(),
                hello.obs_dim,
                hello.action_dim
            )));
        }
        Ok(robot)
    }

    /// What the controller said at the session's start.
    pub fn hello(&self) -> &Hello {
        &self.hello
    }

    /// What is at the other end.
    pub fn name(&self) -> String {
        self.wire.name()
    }

    /// Whether `file` can be pushed: a valid model within the slot and every capacity; `Err`
    /// names each limit it exceeds, with the numbers.
    pub fn check_fits(&self, file: &[u8]) -> Result<(), RobotError> {
        let model = Model::from_bytes(file)
            .map_err(|e| RobotError::DoesNotFit(format!("the model to push is invalid: {e}")))?;
        let caps = self.hello.capacities();
        let widest = model.max_hidden();
        let n = if model.members() > 0 {
            usize::from(model.selection().candidates)
        } else {
            0
        };
        let needs = [
            (
                "bytes (its RAM slot)",
                file.len(),
                self.hello.slot_bytes as usize,
            ),
            ("observations (OBS)", model.obs_dim(), caps.obs),
            ("hidden units (HIDDEN)", widest, caps.hidden),
            ("ensemble members (MEMBERS)", model.members(), caps.members),
            ("candidates (CANDIDATES)", n, caps.candidates),
            ("actions (ACTIONS)", model.action_dim(), caps.actions),
        ];
        let over: Vec<String> = needs
            .iter()
            .filter(|(_, need, cap)| need > cap)
            .map(|(what, need, cap)| format!("{need} {what}, it holds {cap}"))
            .collect();
        if model.members() == 0 {
            return Err(RobotError::DoesNotFit(
                "the model to push has no ensemble: exploring needs one".into(),
            ));
        }
        if over.is_empty() {
            Ok(())
        } else {
            Err(RobotError::DoesNotFit(format!(
                "{} cannot hold the model: it needs {}",
                self.wire.name(),
                over.join("; ")
            )))
        }
    }

    fn ask(&mut self, request: &Request, what: &'static str) -> Result<Response, RobotError> {
        match self.wire.exchange(request).map_err(RobotError::Link)? {
            Response::Error { code } => Err(RobotError::Refused {
                wire: self.wire.name(),
                request: what,
                code,
            }),
            answer => Ok(answer),
        }
    }

    /// Sends `file` as model `version` and has it committed: it is live from the next tick.
    /// A refusal leaves the old model live.
    pub fn push(&mut self, file: &[u8], version: u32) -> Result<Pushed, RobotError> {
        self.push_with(file, version, |_, _| {})
    }

    /// [`Self::push`], with `tamper` applied to each chunk's bytes before it is sent (offset,
    /// bytes): fault tests corrupt a push on the wire with it.
    pub fn push_with(
        &mut self,
        file: &[u8],
        version: u32,
        mut tamper: impl FnMut(usize, &mut [u8]),
    ) -> Result<Pushed, RobotError> {
        let start = Instant::now();
        let mut frame = vec![0u8; 4 + wire::MAX_FRAME];
        let mut wire_bytes = 0;
        let mut send = |robot: &mut Self, request: &Request, what| {
            wire_bytes += wire::encode(request, &mut frame).unwrap_or(0);
            robot.ask(request, what)
        };
        let mut received = 0;
        for mut request in wire::upload(file, version) {
            let what = match &mut request {
                Request::Begin { .. } => "Begin",
                Request::Chunk { offset, bytes } => {
                    tamper(*offset as usize, bytes);
                    received += bytes.len();
                    "Chunk"
                }
                _ => "Commit",
            };
            let commit = matches!(request, Request::Commit { .. });
            match send(self, &request, what)? {
                Response::Received { bytes } if !commit && bytes as usize == received => {}
                Response::Committed { version: live } if commit && live == version => {}
                other => return Err(protocol(&*self.wire, what, &other)),
            }
        }
        Ok(Pushed {
            file_bytes: file.len(),
            wire_bytes,
            seconds: start.elapsed().as_secs_f64(),
        })
    }

    /// The start of a push that never finishes: `Begin` and the first `chunks` chunks of `file`
    /// (fault tests: the line drops in the middle of a push).
    pub fn push_partial(
        &mut self,
        file: &[u8],
        version: u32,
        chunks: usize,
    ) -> Result<(), RobotError> {
        // Begin and the chunks, never the Commit.
        for request in wire::upload(file, version).take(1 + chunks) {
            if matches!(request, Request::Commit { .. }) {
                break;
            }
            let what = match request {
                Request::Begin { .. } => "Begin",
                _ => "Chunk",
            };
            self.ask(&request, what)?;
        }
        Ok(())
    }

    /// Sets the controller's sampler to `state` ([`bex_core::Rng::state`]).
    pub fn set_rng(&mut self, state: [u64; 2]) -> Result<(), RobotError> {
        match self.ask(&Request::SetRng { state }, "SetRng")? {
            Response::Ready { .. } => Ok(()),
            other => Err(protocol(&*self.wire, "SetRng", &other)),
        }
    }

    /// One exploration tick on `obs`, within `budget` clock counts if given.
    pub fn explore(&mut self, obs: &[f32], budget: Option<u64>) -> Result<Explored, RobotError> {
        self.send_explore(obs, budget)?;
        self.receive_explored()
    }

    /// Sends an exploration tick without waiting: the controller computes while the host does
    /// something else (learns); [`Self::receive_explored`] takes the answer.
    pub fn send_explore(&mut self, obs: &[f32], budget: Option<u64>) -> Result<(), RobotError> {
        let request = Request::explore(obs, budget)
            .map_err(|e| RobotError::DoesNotFit(format!("{} observations: {e}", obs.len())))?;
        self.wire.send(&request).map_err(RobotError::Link)
    }

    /// The answer to the tick [`Self::send_explore`] sent.
    pub fn receive_explored(&mut self) -> Result<Explored, RobotError> {
        let answer = match self.wire.receive().map_err(RobotError::Link)? {
            Response::Error { code } => {
                return Err(RobotError::Refused {
                    wire: self.wire.name(),
                    request: "Explore",
                    code,
                });
            }
            answer => answer,
        };
        match answer {
            Response::Explored {
                action,
                instructions,
                scored,
                version,
            } if action.len() == usize::from(self.hello.action_dim) => Ok(Explored {
                action: action.to_vec(),
                cost: instructions,
                scored: usize::from(scored),
                version,
            }),
            other => Err(protocol(&*self.wire, "Explore", &other)),
        }
    }

    /// The wire, for fault injection.
    pub fn wire_mut(&mut self) -> &mut dyn Wire {
        &mut *self.wire
    }
}

fn protocol(wire: &dyn Wire, request: &'static str, answer: &Response) -> RobotError {
    RobotError::Protocol {
        wire: wire.name(),
        request,
        answer: format!("{answer:?}"),
    }
}

/// The PIL server of the firmware, [`bex_core::pil::serve::run`] with the host controller's
/// capacities, on a thread of this process and a socket pair: the controller in the loop with
/// no emulator (`bex train --explorer int8`). Its clock counts nanoseconds.
pub struct InProcess {
    stream: UnixStream,
    server: Option<std::thread::JoinHandle<serve::Ended>>,
    frame: Vec<u8>,
}

/// Longest wait for an answer from the in-process server (it never takes long; a wait this long
/// means it is gone).
const IN_PROCESS_TIMEOUT: Duration = Duration::from_secs(60);

impl InProcess {
    /// Starts the server with `initial` as its live model (version 0) and two slots of
    /// `slot_bytes` each.
    pub fn start(initial: Vec<u8>, slot_bytes: usize) -> Result<Self, SimError> {
        let io = |e: std::io::Error| SimError::Pil(format!("in-process controller: {e}"));
        let (host, firmware) = UnixStream::pair().map_err(io)?;
        host.set_read_timeout(Some(IN_PROCESS_TIMEOUT))
            .map_err(io)?;
        let server = std::thread::Builder::new()
            .name("bex-controller".into())
            // The host controller's buffers live on this thread's stack.
            .stack_size(16 << 20)
            .spawn(move || {
                let mut link = Socket(firmware);
                let (mut a, mut b) = (vec![0u8; slot_bytes], vec![0u8; slot_bytes]);
                let mut server = serve::Server::new();
                let mut clock = Nanos(Instant::now());
                serve::run::<128, 256, 8, 128, 16>(
                    &mut server,
                    &initial,
                    [&mut a, &mut b],
                    &mut link,
                    &mut clock,
                )
            })
            .map_err(io)?;
        Ok(Self {
            stream: host,
            server: Some(server),
            frame: vec![0; 4 + wire::MAX_FRAME],
        })
    }

    fn gone(&mut self, what: &str) -> SimError {
        // The server has ended if the stream broke; say how.
        let ended = match self.server.take() {
            Some(handle) if handle.is_finished() => match handle.join() {
                Ok(ended) => format!("; the server ended: {ended:?}"),
                Err(_) => "; the server panicked".into(),
            },
            other => {
                self.server = other;
                String::new()
            }
        };
        SimError::Pil(format!("in-process controller: {what}{ended}"))
    }
}

/// The server's end of the socket pair.
struct Socket(UnixStream);

impl Link for Socket {
    fn read_exact(&mut self, buf: &mut [u8]) -> Result<(), LinkError> {
        self.0.read_exact(buf).map_err(|_| LinkError::Closed)
    }
    fn write_all(&mut self, buf: &[u8]) -> Result<(), LinkError> {
        self.0.write_all(buf).map_err(|_| LinkError::Closed)
    }
}

/// Nanoseconds since the server started.
struct Nanos(Instant);

impl Clock for Nanos {
    fn now(&mut self) -> u64 {
        u64::try_from(self.0.elapsed().as_nanos()).unwrap_or(u64::MAX)
    }
}

impl Wire for InProcess {
    fn send(&mut self, request: &Request) -> Result<(), SimError> {
        let len = wire::encode(request, &mut self.frame)
            .map_err(|e| SimError::Pil(format!("cannot encode: {e}")))?;
        if let Err(e) = self.stream.write_all(&self.frame[..len]) {
            return Err(self.gone(&format!("cannot send ({e})")));
        }
        Ok(())
    }

    fn receive(&mut self) -> Result<Response, SimError> {
        let mut prefix = [0u8; 4];
        if let Err(e) = self.stream.read_exact(&mut prefix) {
            return Err(self.gone(&format!("no answer ({e})")));
        }
        let body = wire::body_len(prefix).map_err(|e| self.gone(&format!("bad frame: {e}")))?;
        let mut buf = vec![0u8; body];
        if let Err(e) = self.stream.read_exact(&mut buf) {
            return Err(self.gone(&format!("no answer ({e})")));
        }
        wire::decode(&buf).map_err(|e| self.gone(&format!("bad frame: {e}")))
    }

    fn name(&self) -> String {
        "the in-process controller".into()
    }

    fn inject(&mut self, bytes: &[u8]) -> Result<(), SimError> {
        self.stream
            .write_all(bytes)
            .map_err(|e| SimError::Pil(format!("in-process controller: {e}")))
    }

    fn kill(&mut self) {
        let _ = self.stream.shutdown(std::net::Shutdown::Both);
    }
}

impl Drop for InProcess {
    fn drop(&mut self) {
        if let Ok(len) = wire::encode(&Request::Stop, &mut self.frame) {
            let _ = self.stream.write_all(&self.frame[..len]);
        }
        let _ = self.stream.shutdown(std::net::Shutdown::Both);
        if let Some(handle) = self.server.take() {
            let _ = handle.join();
        }
    }
}

/// What a tick of `model` chooses on `obs` with the sampler at `rng` (the action and the executed
/// candidate), computed by the host's own controller: the twin every controller in the loop must
/// equal bit for bit.
pub fn host_tick(
    model: &Model<'_>,
    rng: [u64; 2],
    obs: &[f32],
) -> Result<(Vec<f32>, Option<usize>), bex_core::Error> {
    let mut controller = Box::new(HostController::new(model.clone(), 0)?);
    *controller.rng_mut() = bex_core::Rng::from_state(rng).unwrap_or_else(|| bex_core::Rng::new(0));
    let action = controller.act(obs, bex_core::Mode::Bounded)?.to_vec();
    Ok((action, controller.last_selection().chosen))
}
