//! The firmware side of the PIL protocol: read a request, run the tick, answer, over any byte link.
//!
//! Owns the controller loop every firmware runs (QEMU's semihosting FIFOs and UART, a board's
//! serial port): the same frames, the same answers, the same cost measurement. It knows nothing
//! of how bytes move ([`Link`]) or what a count of the [`Clock`] is (instructions under QEMU's
//! `-icount shift=0`, core cycles on a board); the firmware decides what to do when the host
//! stops or the stream breaks ([`Served`]). Like the rest of the crate it never allocates and
//! never panics; it blocks only inside the link.

use super::{FRAME_ERROR, MAX_FRAME, PilError, Request, Response, body_len, decode, encode};
use crate::{Controller, Rng};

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

/// A free-running counter that times one tick: the cost reported is the difference of two
/// readings (wrapping), so it must not wrap twice within a tick.
pub trait Clock {
    /// The current count.
    fn now(&mut self) -> u64;
}

/// How one [`Server::serve_one`] call ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Served {
    /// A request was answered; serve the next.
    Answered,
    /// The host sent `Stop` (no answer is due).
    Stop,
    /// The request did not decode: it was answered with `Error { code: FRAME_ERROR }`, and the
    /// bytes that follow cannot be trusted to start on a frame boundary.
    Broken(PilError),
    /// The link failed.
    Link(LinkError),
}

/// Frame buffers for [`Server::serve_one`] (about 2 KiB: keep it in a static or a long-lived frame).
pub struct Server {
    body: [u8; MAX_FRAME],
    frame: [u8; MAX_FRAME + 4],
}

impl Default for Server {
    fn default() -> Self {
        Self::new()
    }
}

impl Server {
    /// Empty buffers.
    pub const fn new() -> Self {
        Self {
            body: [0; MAX_FRAME],
            frame: [0; MAX_FRAME + 4],
        }
    }

    /// Reads one request from `link`, runs it on `controller` (timing `act` with `clock`) and
    /// writes the answer. See [`crate::pil`] for the exchange.
    pub fn serve_one<
        const OBS: usize,
        const HIDDEN: usize,
        const MEMBERS: usize,
        const CANDIDATES: usize,
        const ACTIONS: usize,
    >(
        &mut self,
        controller: &mut Controller<'_, OBS, HIDDEN, MEMBERS, CANDIDATES, ACTIONS>,
        link: &mut impl Link,
        clock: &mut impl Clock,
    ) -> Served {
        let mut prefix = [0u8; 4];
        if let Err(e) = link.read_exact(&mut prefix) {
            return Served::Link(e);
        }
        let request = match body_len(prefix) {
            Ok(len) => {
                let body = &mut self.body[..len];
                if let Err(e) = link.read_exact(body) {
                    return Served::Link(e);
                }
                decode::<Request>(body)
            }
            Err(e) => Err(e),
        };
        let (response, broken) = match request {
            Ok(Request::Stop) => return Served::Stop,
            Ok(Request::Reset { seed }) => {
                *controller.rng_mut() = Rng::new(seed);
                let m = controller.model();
                let response = Response::Ready {
                    obs_dim: m.obs_dim() as u16,
                    action_dim: m.action_dim() as u16,
                };
                (response, None)
            }
            Ok(Request::Tick { mode, obs }) => {
                let t0 = clock.now();
                let result = controller.act(&obs, mode);
                let cost = clock.now().wrapping_sub(t0);
                match result {
                    // An action never exceeds a frame: the model's action dim fits MAX_VALUES
                    // (the reader caps it), so the conversion fails only on a broken invariant.
                    Ok(action) => match heapless::Vec::from_slice(action) {
                        Ok(action) => (
                            Response::Action {
                                action,
                                instructions: cost,
                            },
                            None,
                        ),
                        Err(()) => (
                            Response::Error { code: FRAME_ERROR },
                            Some(PilError::TooLong),
                        ),
                    },
                    Err(e) => (Response::Error { code: e.code() }, None),
                }
            }
            Err(e) => (Response::Error { code: FRAME_ERROR }, Some(e)),
        };
        let written = match encode(&response, &mut self.frame) {
            Ok(n) => link.write_all(&self.frame[..n]),
            Err(_) => Err(LinkError::Line),
        };
        match (written, broken) {
            (Err(e), _) => Served::Link(e),
            (Ok(()), Some(e)) => Served::Broken(e),
            (Ok(()), None) => Served::Answered,
        }
    }
}

#[cfg(all(test, feature = "std"))]
mod tests {
    extern crate std;
    use super::*;
    use crate::Mode;
    use crate::export::{FloatActor, ModelSpec, build};
    use crate::{HostController, Model, SelectionParams};
    use std::vec::Vec;

    /// Requests in, responses out, in memory.
    struct Memory {
        input: Vec<u8>,
        at: usize,
        output: Vec<u8>,
    }

    impl Link for Memory {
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

    /// Advances 7 per reading.
    struct Steps(u64);
    impl Clock for Steps {
        fn now(&mut self) -> u64 {
            self.0 += 7;
            self.0
        }
    }

    fn model_bytes() -> Vec<u8> {
        let mut rng = Rng::new(3);
        let actor = FloatActor::random(4, &[8], 2, &mut rng);
        let selection = SelectionParams::default();
        let spec = ModelSpec::unit("Test-v0", &actor, None, selection, &[0.5; 4 * 4]);
        build(&spec).unwrap().bytes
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

    #[test]
    fn ticks_answer_the_controllers_action_and_the_clocks_difference() {
        let bytes = model_bytes();
        let model = Model::from_bytes(&bytes).unwrap();
        let mut served = HostController::new(model.clone(), 0).unwrap();
        let mut reference = HostController::new(model, 0).unwrap();
        let obs = [0.1, -0.2, 0.3, 0.0];
        let mut link = Memory {
            input: frames(&[
                Request::Reset { seed: 5 },
                Request::tick(Mode::Mean, &obs).unwrap(),
                Request::tick(Mode::Bounded, &obs).unwrap(),
                Request::Stop,
            ]),
            at: 0,
            output: Vec::new(),
        };
        let mut server = Server::new();
        let mut clock = Steps(0);
        let ends: Vec<Served> = (0..5)
            .map(|_| server.serve_one(&mut served, &mut link, &mut clock))
            .collect();
        assert_eq!(
            ends,
            [
                Served::Answered,
                Served::Answered,
                Served::Answered,
                Served::Stop,
                Served::Link(LinkError::Closed)
            ]
        );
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
        let mut controller = HostController::new(Model::from_bytes(&bytes).unwrap(), 0).unwrap();
        let mut server = Server::new();
        let mut clock = Steps(0);
        for (input, why) in [
            (std::vec![0, 0, 0, 0], PilError::BadLength),
            (std::vec![1, 0, 0, 0, 9], PilError::Malformed),
        ] {
            let mut link = Memory {
                input,
                at: 0,
                output: Vec::new(),
            };
            let end = server.serve_one(&mut controller, &mut link, &mut clock);
            assert_eq!(end, Served::Broken(why));
            assert_eq!(
                responses(&link.output),
                [Response::Error { code: FRAME_ERROR }]
            );
        }
    }
}
