//! Processor-in-the-loop server: [`bex_core::pil`] frames over two semihosting FIFOs.
//!
//! Reads `Request`s from `bex-obs.fifo`, answers each on `bex-act.fifo` (see the protocol in
//! `bex_core::pil`), and exits QEMU with status 0 on `Stop`, non-zero on a broken stream.
#![no_std]
#![no_main]

use bex_core::pil::{self, ACT_PATH, FRAME_ERROR, MAX_FRAME, OBS_PATH, Request, Response};
use bex_core::{Model, Rng};
use bex_firmware::{Ctl, MODEL, counter, exit, host};
use cortex_m_rt::entry;
use cortex_m_semihosting::hprintln;

#[entry]
fn main() -> ! {
    let Some(peripherals) = cortex_m::Peripherals::take() else {
        exit(false)
    };
    counter::start(peripherals.SYST);
    let per_count = counter::instructions_per_count();
    let model = match Model::from_bytes(MODEL) {
        Ok(m) => m,
        Err(e) => {
            hprintln!("bex-pil error: {}", e);
            exit(false)
        }
    };
    let Some(controller) = cortex_m::singleton!(: Option<Ctl> = Ctl::new(model, 0).ok()) else {
        exit(false)
    };
    let Some(controller) = controller.as_mut() else {
        hprintln!("bex-pil error: the model does not fit the controller");
        exit(false)
    };
    let (Some(requests), Some(responses)) = (
        host::File::open(OBS_PATH, host::READ),
        host::File::open(ACT_PATH, host::WRITE),
    ) else {
        hprintln!(
            "bex-pil error: cannot open {} and {} in QEMU's working directory",
            OBS_PATH,
            ACT_PATH
        );
        exit(false)
    };
    let mut body = [0u8; MAX_FRAME];
    let mut frame = [0u8; MAX_FRAME + 4];
    loop {
        let mut prefix = [0u8; 4];
        if requests.read_exact(&mut prefix).is_none() {
            hprintln!("bex-pil error: request stream closed without Stop");
            exit(false)
        }
        let request = pil::body_len(prefix).ok().and_then(|len| {
            let body = body.get_mut(..len)?;
            requests.read_exact(body)?;
            pil::decode::<Request>(body).ok()
        });
        let (response, broken) = match request {
            Some(Request::Stop) => exit(true),
            Some(Request::Reset { seed }) => {
                *controller.rng_mut() = Rng::new(seed);
                let m = controller.model();
                (
                    Response::Ready {
                        obs_dim: m.obs_dim() as u16,
                        action_dim: m.action_dim() as u16,
                    },
                    false,
                )
            }
            Some(Request::Tick { mode, obs }) => {
                let t0 = counter::now();
                let result = controller.act(&obs, mode);
                let instructions = (counter::now() - t0) * per_count;
                match result {
                    Ok(action) => match heapless::Vec::from_slice(action) {
                        Ok(action) => (
                            Response::Action {
                                action,
                                instructions,
                            },
                            false,
                        ),
                        Err(()) => (Response::Error { code: FRAME_ERROR }, true),
                    },
                    Err(e) => (Response::Error { code: e.code() }, false),
                }
            }
            None => (Response::Error { code: FRAME_ERROR }, true),
        };
        let sent = pil::encode(&response, &mut frame)
            .ok()
            .and_then(|n| responses.write_all(&frame[..n]));
        if sent.is_none() || broken {
            hprintln!("bex-pil error: broken frame stream");
            exit(false)
        }
    }
}
