//! The firmware side of the PIL protocol: read a request, run the tick, answer, over any byte link.
//!
//! Owns the controller loop every firmware runs (QEMU's semihosting FIFOs and UART, a board's
//! serial port) and the host's reference of it: one entry point, [`run`], with the same frames,
//! the same answers, the same cost measurement, the same weight pushes. It knows nothing of how
//! bytes move ([`Link`]) or what a count of the [`Clock`] is (instructions under QEMU's
//! `-icount shift=0`, core cycles on a board, nanoseconds on a host); the firmware decides what
//! to do when the host stops or the stream breaks ([`Ended`]). Like the rest of the crate it
//! never allocates, never panics and has no `unsafe`; it blocks only inside the link.
//!
//! **Double buffering without `unsafe`.** A [`Controller`] borrows its [`Model`] from the
//! model's bytes, so it cannot outlive them nor be re-pointed at other bytes. [`run`] therefore
//! owns the bytes instead: the initial model (`initial`, in flash or anywhere) and two RAM
//! `slots`. It builds the controller on the live bytes and serves requests until a `Commit`
//! passes; a push is received into the spare slot meanwhile (the live bytes are never written).
//! After the `Committed` answer it drops the controller, builds one on the slot just committed
//! (moving the PRNG's state across, so the sampler's stream goes on), and the slot that was
//! live becomes the spare. The swap happens between two requests, never inside a tick.
//!
//! **Memory.** The controller lives in [`run`]'s stack frame: budget `size_of::<Controller<...>>()`
//! (about 47 KiB for [`crate::HostController`]'s capacities, 4 to 8 KiB for the firmwares' test
//! models) plus the rest of the loop's frames (the decoded request and response, postcard,
//! the kernels): on the Cortex-M4 the stack's high-water mark over a training session is the
//! controller plus 7.8 KiB (QEMU, the `pil` firmware's stack painting; the controller is built
//! in place). [`Server`] holds the frame buffers (about 2 KiB) and the upload's state.
//!
//! **Sessions.** Each [`run`] is one session: it starts on `initial` at version 0 with the PRNG
//! seeded 0 (as if `Reset { seed: 0 }` had been sent) and no upload, whatever a previous run
//! committed. A firmware that serves forever (a board) calls it again after [`Ended::Stop`] or a
//! broken stream, so a host that pushed a model must push it again in its next session (a
//! training session always pushes at its start).

use super::{
    BAD_RNG_STATE, FRAME_ERROR, Hello, MAX_FRAME, PilError, Request, Response, UPLOAD_CRC,
    UPLOAD_DIMS, UPLOAD_INCOMPLETE, UPLOAD_OUT_OF_ORDER, UPLOAD_TOO_LARGE, body_len, decode,
    encode,
};
use crate::crc::crc32;
use crate::{Controller, Deadline, Error, Model, Rng};

/// A blocking, reliable byte stream to the host.
pub trait Link {
    /// Fills `buf` completely, or fails (stream closed, line error).
    fn read_exact(&mut self, buf: &mut [u8]) -> Result<(), LinkError>;
    /// Writes all of `buf`, or fails.
    fn write_all(&mut self, buf: &[u8]) -> Result<(), LinkError>;
}

/// The link failed: no frame can be read or written any more.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum LinkError {
    /// The host closed its end (end of file).
    Closed,
    /// The line reported an error (overrun, framing, noise, parity).
    Line,
}

/// A link over bytes in memory (`std`): the host's requests in, the server's responses collected
/// in [`Self::output`]. Reading past the requests is [`LinkError::Closed`], as a host closing its
/// end. What a server's tests, its fuzz target and a replay of a recorded session run on.
#[cfg(feature = "std")]
#[derive(Clone, Debug, Default)]
pub struct Script {
    input: std::vec::Vec<u8>,
    at: usize,
    /// Every byte the server wrote, in order.
    pub output: std::vec::Vec<u8>,
}

#[cfg(feature = "std")]
impl Script {
    /// A link that reads `input` (whole frames, or any bytes) and then is closed.
    pub fn new(input: std::vec::Vec<u8>) -> Self {
        Self {
            input,
            ..Self::default()
        }
    }
}

#[cfg(feature = "std")]
impl Link for Script {
    fn read_exact(&mut self, buf: &mut [u8]) -> Result<(), LinkError> {
        let rest = self.input.get(self.at..self.at + buf.len());
        buf.copy_from_slice(rest.ok_or(LinkError::Closed)?);
        self.at += buf.len();
        Ok(())
    }
    fn write_all(&mut self, buf: &[u8]) -> Result<(), LinkError> {
        self.output.extend_from_slice(buf);
        Ok(())
    }
}

/// A free-running counter that times one tick: the cost reported is the difference of two
/// readings (wrapping), so it must not wrap twice within a tick.
pub trait Clock {
    /// The current count.
    fn now(&mut self) -> u64;
}

/// Why a [`run`] returned.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Ended {
    /// The host sent `Stop` (no answer is due): the session is over.
    Stop,
    /// A request did not decode: it was answered with `Error { code: FRAME_ERROR }`, and the
    /// bytes that follow cannot be trusted to start on a frame boundary.
    Broken(PilError),
    /// The link failed.
    Link(LinkError),
    /// The initial model is not a valid weights file ([`Error::Format`]) or exceeds the
    /// controller's capacities ([`Error::Capacity`]); nothing was read from the link.
    Initial(Error),
    /// The model just committed could not be rebuilt. Cannot happen (`Commit` checks exactly
    /// what building needs, on the same bytes, which nothing writes in between); the variant
    /// keeps [`run`] total without a panic path.
    Rebuild(Error),
}

/// How one request ended, inside [`run`].
enum Served {
    /// Answered; serve the next.
    Answered,
    /// `Commit` passed and was answered: make the spare slot's first `len` bytes the live model.
    Swap {
        /// The committed file's length.
        len: usize,
    },
    /// The session is over.
    End(Ended),
}

/// A push in progress: what `Begin` announced and how much has arrived.
#[derive(Clone, Copy, Debug)]
struct Upload {
    version: u32,
    len: usize,
    crc: u32,
    received: usize,
}

/// Where the live model's bytes are.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Live {
    /// `initial`; the spare is slot 0.
    Initial,
    /// Slot 0; the spare is slot 1.
    First,
    /// Slot 1; the spare is slot 0.
    Second,
}

/// Frame buffers and upload state for [`run`] (about 2 KiB: keep it in a static or a
/// long-lived frame).
pub struct Server {
    body: [u8; MAX_FRAME],
    frame: [u8; MAX_FRAME + 4],
    upload: Option<Upload>,
    version: u32,
}

impl Default for Server {
    fn default() -> Self {
        Self::new()
    }
}

/// Serves one session: the PIL exchange of [`crate::pil`] on a controller with the given
/// capacities, over `link`, timing each tick with `clock`, until the host sends `Stop`, a frame
/// does not decode or the link fails ([`Ended`]).
///
/// The first live model is `initial` (version 0); pushes are received into `slots` and swapped
/// in when committed (see the module docs). A push may carry at most the shorter slot's length
/// (what `Hello` reports as `slot_bytes`; empty slots refuse every push). Returns
/// [`Ended::Initial`] at once when `initial` is not a valid model for these capacities.
pub fn run<
    const OBS: usize,
    const HIDDEN: usize,
    const MEMBERS: usize,
    const CANDIDATES: usize,
    const ACTIONS: usize,
>(
    server: &mut Server,
    initial: &[u8],
    slots: [&mut [u8]; 2],
    link: &mut impl Link,
    clock: &mut impl Clock,
) -> Ended {
    let [first, second] = slots;
    let slot_bytes = first.len().min(second.len());
    server.upload = None;
    server.version = 0;
    let (mut live, mut len) = (Live::Initial, initial.len());
    let mut rng = Rng::new(0);
    loop {
        let (bytes, spare): (&[u8], &mut [u8]) = match live {
            Live::Initial => (initial, &mut *first),
            Live::First => (&*first, &mut *second),
            Live::Second => (&*second, &mut *first),
        };
        let bytes = bytes.get(..len).unwrap_or(bytes);
        let spare = spare.get_mut(..slot_bytes).unwrap_or_default();
        let built = Model::from_bytes(bytes)
            .map_err(Error::Format)
            .and_then(|model| {
                Controller::<OBS, HIDDEN, MEMBERS, CANDIDATES, ACTIONS>::new(model, 0)
            });
        let mut controller = match built {
            Ok(c) => c,
            Err(e) if live == Live::Initial => return Ended::Initial(e),
            Err(e) => return Ended::Rebuild(e),
        };
        *controller.rng_mut() = rng;
        let committed = loop {
            match server.serve_one(&mut controller, spare, link, clock) {
                Served::Answered => {}
                Served::Swap { len } => break len,
                Served::End(end) => return end,
            }
        };
        rng = controller.rng_mut().clone();
        len = committed;
        live = match live {
            Live::Initial | Live::Second => Live::First,
            Live::First => Live::Second,
        };
    }
}

/// `value` as a `u16`, saturating (capacities and dims on the wire).
fn wire_u16(value: usize) -> u16 {
    u16::try_from(value).unwrap_or(u16::MAX)
}

impl Server {
    /// Empty buffers, no upload, version 0.
    pub const fn new() -> Self {
        Self {
            body: [0; MAX_FRAME],
            frame: [0; MAX_FRAME + 4],
            upload: None,
            version: 0,
        }
    }

    /// The live model's version in the current (or last) session: 0 for the initial model,
    /// else the last committed push's.
    pub fn version(&self) -> u32 {
        self.version
    }

    /// Reads one request from `link`, runs it on `controller` (timing the tick with `clock`,
    /// receiving pushes into `spare`) and writes the answer. See [`crate::pil`] for the exchange.
    fn serve_one<
        const OBS: usize,
        const HIDDEN: usize,
        const MEMBERS: usize,
        const CANDIDATES: usize,
        const ACTIONS: usize,
    >(
        &mut self,
        controller: &mut Controller<'_, OBS, HIDDEN, MEMBERS, CANDIDATES, ACTIONS>,
        spare: &mut [u8],
        link: &mut impl Link,
        clock: &mut impl Clock,
    ) -> Served {
        let mut prefix = [0u8; 4];
        if let Err(e) = link.read_exact(&mut prefix) {
            return Served::End(Ended::Link(e));
        }
        let request = match body_len(prefix) {
            Ok(len) => {
                let body = &mut self.body[..len];
                if let Err(e) = link.read_exact(body) {
                    return Served::End(Ended::Link(e));
                }
                decode::<Request>(body)
            }
            Err(e) => Err(e),
        };
        let mut swap = None;
        let (response, broken) = match request {
            Ok(Request::Stop) => return Served::End(Ended::Stop),
            Ok(Request::Reset { seed }) => {
                *controller.rng_mut() = Rng::new(seed);
                (ready(controller.model()), None)
            }
            Ok(Request::Tick { mode, obs }) => {
                let t0 = clock.now();
                let result = controller.act(&obs, mode);
                let cost = clock.now().wrapping_sub(t0);
                match result.map(heapless::Vec::from_slice) {
                    Ok(Ok(action)) => (
                        Response::Action {
                            action,
                            instructions: cost,
                        },
                        None,
                    ),
                    // An action never exceeds a frame: the model's action dim fits MAX_VALUES
                    // (the reader caps it), so the conversion fails only on a broken invariant.
                    Ok(Err(())) => (
                        Response::Error { code: FRAME_ERROR },
                        Some(PilError::TooLong),
                    ),
                    Err(e) => (Response::Error { code: e.code() }, None),
                }
            }
            Ok(Request::Hello) => {
                let c = Controller::<OBS, HIDDEN, MEMBERS, CANDIDATES, ACTIONS>::CAPACITIES;
                let m = controller.model();
                let hello = Hello {
                    capacities: [c.obs, c.hidden, c.members, c.candidates, c.actions].map(wire_u16),
                    slot_bytes: u32::try_from(spare.len()).unwrap_or(u32::MAX),
                    obs_dim: wire_u16(m.obs_dim()),
                    action_dim: wire_u16(m.action_dim()),
                    version: self.version,
                };
                (Response::Hello(hello), None)
            }
            Ok(Request::Begin { version, len, crc }) => {
                self.upload = None;
                match usize::try_from(len) {
                    Ok(len) if len <= spare.len() => {
                        self.upload = Some(Upload {
                            version,
                            len,
                            crc,
                            received: 0,
                        });
                        (Response::Received { bytes: 0 }, None)
                    }
                    _ => (
                        Response::Error {
                            code: UPLOAD_TOO_LARGE,
                        },
                        None,
                    ),
                }
            }
            Ok(Request::Chunk { offset, bytes }) => match self.receive(offset, &bytes, spare) {
                Ok(received) => (Response::Received { bytes: received }, None),
                Err(code) => {
                    self.upload = None;
                    (Response::Error { code }, None)
                }
            },
            Ok(Request::Commit { version }) => {
                let upload = self.upload.take();
                match verify::<OBS, HIDDEN, MEMBERS, CANDIDATES, ACTIONS>(
                    upload,
                    version,
                    spare,
                    controller.model(),
                ) {
                    Ok(len) => {
                        self.version = version;
                        swap = Some(len);
                        (Response::Committed { version }, None)
                    }
                    Err(code) => (Response::Error { code }, None),
                }
            }
            Ok(Request::SetRng { state }) => match Rng::from_state(state) {
                Some(rng) => {
                    *controller.rng_mut() = rng;
                    (ready(controller.model()), None)
                }
                None => (
                    Response::Error {
                        code: BAD_RNG_STATE,
                    },
                    None,
                ),
            },
            Ok(Request::Explore { obs, budget }) => {
                let t0 = clock.now();
                // `None` is `act(obs, Mode::Bounded)` itself (which is this same call).
                let result = match budget {
                    None => controller.act_within(&obs, &mut Deadline::unlimited()),
                    Some(budget) => {
                        // No hint: the controller's own measurements, so the first budgeted
                        // tick of each controller (session start, each swap) scores its first
                        // group unchecked (same-architecture models cost the same, but a fresh
                        // controller has measured nothing yet).
                        let mut deadline = Deadline {
                            clock: || clock.now(),
                            budget,
                            group_cost_hint: 0,
                        };
                        controller.act_within(&obs, &mut deadline)
                    }
                };
                let cost = clock.now().wrapping_sub(t0);
                match result.map(|t| (heapless::Vec::from_slice(t.action), t.candidates)) {
                    Ok((Ok(action), scored)) => (
                        Response::Explored {
                            action,
                            instructions: cost,
                            scored: wire_u16(scored),
                            version: self.version,
                        },
                        None,
                    ),
                    // As for `Tick`: only a broken invariant gets here.
                    Ok((Err(()), _)) => (
                        Response::Error { code: FRAME_ERROR },
                        Some(PilError::TooLong),
                    ),
                    Err(e) => (Response::Error { code: e.code() }, None),
                }
            }
            Err(e) => (Response::Error { code: FRAME_ERROR }, Some(e)),
        };
        let written = match encode(&response, &mut self.frame) {
            Ok(n) => link.write_all(&self.frame[..n]),
            Err(_) => Err(LinkError::Line),
        };
        match (written, broken, swap) {
            (Err(e), _, _) => Served::End(Ended::Link(e)),
            (Ok(()), Some(e), _) => Served::End(Ended::Broken(e)),
            (Ok(()), None, Some(len)) => Served::Swap { len },
            (Ok(()), None, None) => Served::Answered,
        }
    }

    /// Stores a chunk at `offset` of the upload in `spare`; the bytes received so far, or the
    /// error code (the caller then discards the upload).
    fn receive(&mut self, offset: u32, bytes: &[u8], spare: &mut [u8]) -> Result<u32, u8> {
        let upload = self.upload.as_mut().ok_or(UPLOAD_OUT_OF_ORDER)?;
        let end = upload.received.saturating_add(bytes.len());
        let in_order = usize::try_from(offset) == Ok(upload.received) && end <= upload.len;
        let target = spare.get_mut(upload.received..end);
        match target {
            Some(target) if in_order => {
                target.copy_from_slice(bytes);
                upload.received = end;
                u32::try_from(end).map_err(|_| UPLOAD_OUT_OF_ORDER)
            }
            _ => Err(UPLOAD_OUT_OF_ORDER),
        }
    }
}

/// The answer to `Reset` and `SetRng`.
fn ready(model: &Model<'_>) -> Response {
    Response::Ready {
        obs_dim: wire_u16(model.obs_dim()),
        action_dim: wire_u16(model.action_dim()),
    }
}

/// `Commit { version }`'s checks, in the documented order: the upload is whole and of this
/// version, its CRC matches, it is a weights file, with the live model's `D` and `A`, within the
/// capacities. The committed file's length, or the error code.
fn verify<
    const OBS: usize,
    const HIDDEN: usize,
    const MEMBERS: usize,
    const CANDIDATES: usize,
    const ACTIONS: usize,
>(
    upload: Option<Upload>,
    version: u32,
    spare: &[u8],
    live: &Model<'_>,
) -> Result<usize, u8> {
    let upload = upload
        .filter(|u| u.received == u.len && u.version == version)
        .ok_or(UPLOAD_INCOMPLETE)?;
    let file = spare.get(..upload.len).ok_or(UPLOAD_INCOMPLETE)?;
    if crc32(file) != upload.crc {
        return Err(UPLOAD_CRC);
    }
    let model = Model::from_bytes(file).map_err(|e| Error::Format(e).code())?;
    if model.obs_dim() != live.obs_dim() || model.action_dim() != live.action_dim() {
        return Err(UPLOAD_DIMS);
    }
    Controller::<OBS, HIDDEN, MEMBERS, CANDIDATES, ACTIONS>::check_fits(&model)
        .map_err(|e| e.code())?;
    Ok(upload.len)
}

#[cfg(all(test, feature = "std"))]
mod tests {
    extern crate std;
    use super::*;
    use crate::Mode;
    use crate::export::{FloatActor, FloatEnsemble, ModelSpec, build};
    use crate::pil::MAX_CHUNK;
    use crate::{HostController, SelectionParams};
    use std::boxed::Box;
    use std::vec::Vec;

    /// The requests' frames, as a host sends them.
    fn script(requests: &[Request]) -> Script {
        Script::new(frames(requests))
    }

    /// Advances 7 per reading.
    struct Steps(u64);
    impl Clock for Steps {
        fn now(&mut self) -> u64 {
            self.0 += 7;
            self.0
        }
    }

    /// D = 4, A = 2, actor `hidden`, ensemble 3 x [8] with N = 8 when `ensemble`.
    fn model(seed: u64, d: usize, hidden: usize, ensemble: bool) -> Vec<u8> {
        let mut rng = Rng::new(seed);
        let actor = FloatActor::random(d, &[hidden], 2, &mut rng);
        let members = FloatEnsemble::random(3, d, &[8], 2, &mut rng);
        let calibration: Vec<f32> = (0..32 * d).map(|_| rng.normal()).collect();
        let selection = SelectionParams {
            candidates: 8,
            ..SelectionParams::default()
        };
        let members = ensemble.then_some(&members);
        let spec = ModelSpec::unit("Test-v0", &actor, members, selection, &calibration);
        build(&spec).unwrap().bytes
    }

    fn model_bytes() -> Vec<u8> {
        model(3, 4, 8, false)
    }

    fn frames(requests: &[Request]) -> Vec<u8> {
        let mut out = Vec::new();
        let mut buf = [0u8; MAX_FRAME + 4];
        for r in requests {
            let n = encode(r, &mut buf).unwrap();
            out.extend_from_slice(&buf[..n]);
        }
        out
    }

    fn responses(bytes: &[u8]) -> Vec<Response> {
        let mut out = Vec::new();
        let mut at = 0;
        while at < bytes.len() {
            let len = body_len(bytes[at..at + 4].try_into().unwrap()).unwrap();
            out.push(decode(&bytes[at + 4..at + 4 + len]).unwrap());
            at += 4 + len;
        }
        out
    }

    /// The whole push of `file` as `version`: `Begin`, the chunks, `Commit`.
    fn push(file: &[u8], version: u32) -> Vec<Request> {
        crate::pil::upload(file, version).collect()
    }

    /// A small controller type (every test model fits; hidden 16 does not).
    fn serve(initial: &[u8], requests: &[Request], slot: usize) -> (Ended, Vec<Response>) {
        let mut server = Server::new();
        let (mut a, mut b) = (std::vec![0u8; slot], std::vec![0u8; slot + 5]);
        let mut link = script(requests);
        let end = run::<8, 8, 3, 8, 2>(
            &mut server,
            initial,
            [&mut a, &mut b],
            &mut link,
            &mut Steps(0),
        );
        (end, responses(&link.output))
    }

    fn bits(v: &[f32]) -> Vec<u32> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    /// The `Explored` answer's action bits, scored and version.
    fn explored(response: &Response) -> (Vec<u32>, u16, u32) {
        match response {
            Response::Explored {
                action,
                scored,
                version,
                ..
            } => (bits(action), *scored, *version),
            other => panic!("not Explored: {other:?}"),
        }
    }

    #[test]
    fn ticks_answer_the_controllers_action_and_the_clocks_difference() {
        let bytes = model_bytes();
        let model = Model::from_bytes(&bytes).unwrap();
        let mut reference = HostController::new(model, 0).unwrap();
        let obs = [0.1, -0.2, 0.3, 0.0];
        let mut link = script(&[
            Request::Reset { seed: 5 },
            Request::tick(Mode::Mean, &obs).unwrap(),
            Request::tick(Mode::Bounded, &obs).unwrap(),
            Request::Stop,
        ]);
        let mut server = Server::new();
        let mut clock = Steps(0);
        let mut ends = Vec::new();
        for _ in 0..2 {
            let slots = [&mut [0u8; 0][..], &mut []];
            ends.push(run::<128, 256, 8, 128, 16>(
                &mut server,
                &bytes,
                slots,
                &mut link,
                &mut clock,
            ));
        }
        assert_eq!(ends, [Ended::Stop, Ended::Link(LinkError::Closed)]);
        let expected = reference.act(&obs, Mode::Mean).unwrap();
        assert_eq!(
            responses(&link.output),
            [
                Response::Ready {
                    obs_dim: 4,
                    action_dim: 2
                },
                Response::Action {
                    action: heapless::Vec::from_slice(expected).unwrap(),
                    instructions: 7
                },
                // No ensemble: the controller's error code, and the stream goes on.
                Response::Error { code: 5 },
            ]
        );
    }

    #[test]
    fn an_undecodable_request_is_answered_with_frame_error_and_reported_broken() {
        let bytes = model_bytes();
        for (input, why) in [
            (std::vec![0, 0, 0, 0], PilError::BadLength),
            (std::vec![1, 0, 0, 0, 9], PilError::Malformed),
        ] {
            let mut server = Server::new();
            let mut link = Script::new(input);
            let slots = [&mut [0u8; 16][..], &mut [0u8; 16]];
            let end = run::<8, 8, 3, 8, 2>(&mut server, &bytes, slots, &mut link, &mut Steps(0));
            assert_eq!(end, Ended::Broken(why));
            assert_eq!(
                responses(&link.output),
                [Response::Error { code: FRAME_ERROR }]
            );
        }
    }

    #[test]
    fn an_invalid_or_oversized_initial_model_ends_before_reading() {
        let wide = model(1, 4, 16, true);
        for (initial, code) in [(&b"not a model"[..], 1), (&wide[..], 2)] {
            let (end, answers) = serve(initial, &[Request::Hello], 64);
            assert!(
                matches!(end, Ended::Initial(e) if e.code() == code),
                "{end:?}"
            );
            assert!(answers.is_empty());
        }
    }

    #[test]
    fn hello_reports_capacities_slot_and_the_live_model() {
        let old = model(1, 4, 8, true);
        let new = model(2, 4, 8, true);
        let mut requests = std::vec![Request::Hello];
        requests.extend(push(&new, 7));
        requests.push(Request::Hello);
        let (end, answers) = serve(&old, &requests, new.len() + 3);
        assert_eq!(end, Ended::Link(LinkError::Closed));
        let hello = |version| {
            Response::Hello(Hello {
                capacities: [8, 8, 3, 8, 2],
                slot_bytes: new.len() as u32 + 3,
                obs_dim: 4,
                action_dim: 2,
                version,
            })
        };
        assert_eq!(answers.first(), Some(&hello(0)));
        assert_eq!(answers.last(), Some(&hello(7)));
    }

    #[test]
    fn a_push_goes_live_at_commit_with_the_sampler_carried_over() {
        let old = model(1, 4, 8, true);
        let new = model(2, 4, 8, true);
        assert_ne!(old, new);
        assert!(new.len() > MAX_CHUNK, "several chunks: {}", new.len());
        let state = [0x1234_5678_9abc_def0, 42];
        let obs = [
            [0.3, -0.1, 0.7, 0.2],
            [-0.5, 0.4, 0.0, 1.1],
            [0.9, 0.9, -0.9, 0.1],
        ];
        let mut requests = std::vec![
            Request::SetRng { state },
            Request::explore(&obs[0], None).unwrap(),
        ];
        // Ticks between the chunks run the old model.
        for r in push(&new, 1) {
            let commit = matches!(r, Request::Commit { .. });
            requests.push(r);
            if !commit {
                requests.push(Request::explore(&obs[1], None).unwrap());
            }
        }
        requests.push(Request::explore(&obs[2], None).unwrap());
        requests.push(Request::explore(&obs[0], None).unwrap());
        let (end, answers) = serve(&old, &requests, new.len());
        assert_eq!(end, Ended::Link(LinkError::Closed));

        let mut reference =
            Box::new(HostController::new(Model::from_bytes(&old).unwrap(), 0).unwrap());
        *reference.rng_mut() = Rng::from_state(state).unwrap();
        let mut answers = answers.iter();
        assert_eq!(
            answers.next(),
            Some(&Response::Ready {
                obs_dim: 4,
                action_dim: 2
            })
        );
        let want = bits(reference.act(&obs[0], Mode::Bounded).unwrap());
        assert_eq!(explored(answers.next().unwrap()), (want, 8, 0));
        let chunks = new.len().div_ceil(MAX_CHUNK);
        for k in 0..=chunks {
            let received = (k * MAX_CHUNK).min(new.len()) as u32;
            assert_eq!(
                answers.next(),
                Some(&Response::Received { bytes: received })
            );
            let want = bits(reference.act(&obs[1], Mode::Bounded).unwrap());
            assert_eq!(
                explored(answers.next().unwrap()),
                (want, 8, 0),
                "after chunk {k}"
            );
        }
        assert_eq!(answers.next(), Some(&Response::Committed { version: 1 }));
        // A fresh controller on the pushed model with the sampler where the old one left it.
        let carried = reference.rng_mut().clone();
        let mut fresh = Box::new(HostController::new(Model::from_bytes(&new).unwrap(), 0).unwrap());
        *fresh.rng_mut() = carried;
        for o in [&obs[2], &obs[0]] {
            let want = bits(fresh.act(o, Mode::Bounded).unwrap());
            assert_eq!(explored(answers.next().unwrap()), (want, 8, 1));
        }
        assert_eq!(answers.next(), None);
    }

    #[test]
    fn a_second_push_swaps_back_into_the_first_slot() {
        let models = [
            model(1, 4, 8, true),
            model(2, 4, 8, true),
            model(3, 4, 8, true),
        ];
        let obs = [0.3, -0.1, 0.7, 0.2];
        let mut requests = Vec::new();
        for (version, file) in models.iter().enumerate().skip(1) {
            requests.extend(push(file, version as u32 * 10));
            requests.push(Request::explore(&obs, None).unwrap());
        }
        let (_, answers) = serve(&models[0], &requests, models[1].len().max(models[2].len()));
        let mut reference =
            Box::new(HostController::new(Model::from_bytes(&models[0]).unwrap(), 0).unwrap());
        let mut explores = answers
            .iter()
            .filter(|r| matches!(r, Response::Explored { .. }));
        for (version, file) in models.iter().enumerate().skip(1) {
            let rng = reference.rng_mut().clone();
            *reference = HostController::new(Model::from_bytes(file).unwrap(), 0).unwrap();
            *reference.rng_mut() = rng;
            let want = bits(reference.act(&obs, Mode::Bounded).unwrap());
            let got = explored(explores.next().unwrap());
            assert_eq!(got, (want, 8, version as u32 * 10));
        }
    }

    #[test]
    fn refused_pushes_give_their_codes_and_the_old_model_keeps_ticking() {
        let old = model(1, 4, 8, true);
        let new = model(2, 4, 8, true);
        let other_dims = model(2, 5, 8, true);
        let too_wide = model(2, 4, 16, true);
        let slot = new.len().max(other_dims.len()).max(too_wide.len());
        let mut flipped = push(&new, 1);
        if let Some(Request::Chunk { bytes, .. }) = flipped.get_mut(1) {
            bytes[10] ^= 1;
        }
        let begin = |len: usize| Request::Begin {
            version: 1,
            len: len as u32,
            crc: crc32(&new),
        };
        let cases: Vec<(&str, Vec<Request>, u8)> = std::vec![
            ("one flipped byte", flipped, UPLOAD_CRC),
            (
                "commit before the last chunk",
                push(&new, 1)
                    .into_iter()
                    .filter(|r| !matches!(r, Request::Chunk { offset, .. } if *offset > 0))
                    .collect(),
                UPLOAD_INCOMPLETE,
            ),
            (
                "commit of another version",
                {
                    let mut p = push(&new, 1);
                    *p.last_mut().unwrap() = Request::Commit { version: 2 };
                    p
                },
                UPLOAD_INCOMPLETE,
            ),
            (
                "commit without begin",
                std::vec![Request::Commit { version: 1 }],
                UPLOAD_INCOMPLETE
            ),
            (
                "chunk without begin",
                std::vec![Request::chunk(&new, 0)],
                UPLOAD_OUT_OF_ORDER
            ),
            (
                "a gap",
                std::vec![begin(new.len()), Request::chunk(&new, MAX_CHUNK)],
                UPLOAD_OUT_OF_ORDER
            ),
            (
                "past the end",
                std::vec![begin(10), Request::chunk(&new, 0)],
                UPLOAD_OUT_OF_ORDER
            ),
            (
                "larger than the slot",
                std::vec![begin(slot + 1)],
                UPLOAD_TOO_LARGE
            ),
            ("other dims", push(&other_dims, 1), UPLOAD_DIMS),
            ("over capacity", push(&too_wide, 1), 2),
            ("not a weights file", push(b"definitely not bexq", 1), 1),
        ];
        let obs = [0.3, -0.1, 0.7, 0.2];
        for (what, mut requests, code) in cases {
            let before = requests.len();
            // Whatever was refused, the upload is over: a late Commit is incomplete.
            requests.push(Request::explore(&obs, None).unwrap());
            requests.push(Request::Commit { version: 1 });
            requests.push(Request::explore(&obs, None).unwrap());
            requests.push(Request::Hello);
            let (end, answers) = serve(&old, &requests, slot);
            assert_eq!(end, Ended::Link(LinkError::Closed), "{what}");
            let errors: Vec<u8> = answers[..before]
                .iter()
                .filter_map(|r| match r {
                    Response::Error { code } => Some(*code),
                    _ => None,
                })
                .collect();
            assert_eq!(errors, [code], "{what}: {:?}", &answers[..before]);
            let mut reference =
                Box::new(HostController::new(Model::from_bytes(&old).unwrap(), 0).unwrap());
            let first = bits(reference.act(&obs, Mode::Bounded).unwrap());
            let second = bits(reference.act(&obs, Mode::Bounded).unwrap());
            assert_eq!(explored(&answers[before]), (first, 8, 0), "{what}");
            assert_eq!(
                answers[before + 1],
                Response::Error {
                    code: UPLOAD_INCOMPLETE
                },
                "{what}"
            );
            assert_eq!(explored(&answers[before + 2]), (second, 8, 0), "{what}");
            assert!(matches!(
                answers[before + 3],
                Response::Hello(Hello { version: 0, .. })
            ));
        }
    }

    #[test]
    fn set_rng_sets_the_sampler_and_refuses_the_zero_state() {
        let old = model(1, 4, 8, true);
        let obs = [0.3, -0.1, 0.7, 0.2];
        let requests = [
            Request::SetRng { state: [0, 0] },
            Request::SetRng { state: [9, 0] },
            Request::explore(&obs, None).unwrap(),
        ];
        let (_, answers) = serve(&old, &requests, 0);
        assert_eq!(
            answers[0],
            Response::Error {
                code: BAD_RNG_STATE
            }
        );
        let mut reference =
            Box::new(HostController::new(Model::from_bytes(&old).unwrap(), 0).unwrap());
        *reference.rng_mut() = Rng::from_state([9, 0]).unwrap();
        let want = bits(reference.act(&obs, Mode::Bounded).unwrap());
        assert_eq!(explored(&answers[2]), (want, 8, 0));
    }

    #[test]
    fn explore_budgets_cut_candidates_and_none_is_bounded_mode() {
        let old = model(1, 4, 8, true);
        let obs = [0.3, -0.1, 0.7, 0.2];
        let requests = [
            Request::explore(&obs, None).unwrap(),
            Request::explore(&obs, Some(u64::MAX / 2)).unwrap(),
            Request::explore(&obs, Some(0)).unwrap(),
            Request::tick(Mode::Mean, &obs).unwrap(),
            Request::explore(&[0.0; 3], Some(0)).unwrap(),
        ];
        let (_, answers) = serve(&old, &requests, 0);
        let mut reference =
            Box::new(HostController::new(Model::from_bytes(&old).unwrap(), 0).unwrap());
        let none = bits(reference.act(&obs, Mode::Bounded).unwrap());
        let huge = bits(reference.act(&obs, Mode::Bounded).unwrap());
        assert_eq!(explored(&answers[0]), (none, 8, 0));
        assert_eq!(explored(&answers[1]), (huge, 8, 0));
        let mean = bits(reference.act(&obs, Mode::Mean).unwrap());
        assert_eq!(explored(&answers[2]), (mean.clone(), 0, 0));
        assert!(matches!(&answers[3], Response::Action { action, .. } if bits(action) == mean));
        // Errors are Tick's.
        assert_eq!(answers[4], Response::Error { code: 3 });
        // Without an ensemble, as for a bounded tick.
        let (_, answers) = serve(&model_bytes(), &requests[..1], 0);
        assert_eq!(answers, [Response::Error { code: 5 }]);
    }
}
