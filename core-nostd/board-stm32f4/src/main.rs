//! bex-core on a real board: the ST NUCLEO-F446RE (STM32F446RE, Cortex-M4F), serving the
//! processor-in-the-loop protocol of [`bex_core::pil`] over the ST-LINK's virtual COM port.
//!
//! The controller loop is the core's ([`bex_core::pil::serve`]), the same one the QEMU firmware
//! (`core-nostd/firmware`) runs; this file owns only what the board adds: the 168 MHz clock tree
//! (from the internal 16 MHz oscillator, so no solder bridge matters), USART2 on PA2 (TX) / PA3
//! (RX), which the NUCLEO wires to the ST-LINK's USB virtual COM port (`/dev/ttyACM0` on Linux),
//! the DWT cycle counter that times each tick, and defmt logging over RTT.
//!
//! Unlike QEMU's server it never exits: `Stop` ends a host session and the board waits for the
//! next one; a frame that does not decode (or a line error) is answered or logged, the input is
//! drained until the line has been idle for [`RESYNC_IDLE_MS`], and serving resumes.
//!
//! Build and flash (from this folder, board on USB, `probe-rs` installed):
//!
//! ```text
//! BEX_MODEL=/abs/model.bexq cargo run --release      # flash, run, print the defmt log
//! firmware-sim --model /abs/model.bexq --hil /dev/ttyACM0
//! ```
#![no_std]
#![no_main]

use bex_core::pil::serve::{Clock, Link, LinkError, Served, Server};
use bex_core::{Controller, Model};
use cortex_m::peripheral::DWT;
use cortex_m_rt::entry;
use defmt_rtt as _;
use panic_probe as _;
use stm32f4xx_hal::pac::{self, USART2};
use stm32f4xx_hal::prelude::*;
use stm32f4xx_hal::rcc::Config;
use stm32f4xx_hal::serial::Serial;

include!(concat!(env!("OUT_DIR"), "/caps.rs"));
include!(concat!(env!("OUT_DIR"), "/baud.rs"));

/// The weights file (`BEX_MODEL` at build time), in flash.
static MODEL: &[u8] = include_bytes!(env!("BEX_MODEL_PATH"));

/// The core clock every reported cycle count is in (`firmware-sim --mcu-mhz`'s default).
const SYSCLK_MHZ: u32 = 168;

/// After a broken frame, input is discarded until the line has been quiet this long: the host
/// then has given up on its request and the next byte starts a frame.
const RESYNC_IDLE_MS: u32 = 20;

/// The controller sized exactly for [`MODEL`].
type Ctl = Controller<'static, OBS, HIDDEN, MEMBERS, CANDIDATES, ACTIONS>;

/// The DWT cycle counter, widened to 64 bits (it wraps every 25.6 s at 168 MHz; a reading per
/// tick is far more often than that).
struct Cycles {
    last: u32,
    high: u64,
}

impl Clock for Cycles {
    fn now(&mut self) -> u64 {
        let count = DWT::cycle_count();
        if count < self.last {
            self.high += 1 << 32;
        }
        self.last = count;
        self.high | u64::from(count)
    }
}

/// USART2 (the virtual COM port) as the server's [`Link`], polled.
struct Vcp(Serial<USART2>);

impl Link for Vcp {
    fn read_exact(&mut self, buf: &mut [u8]) -> Result<(), LinkError> {
        for byte in buf {
            *byte = nb::block!(embedded_hal_nb::serial::Read::read(&mut self.0))
                .map_err(|_| LinkError::Line)?;
        }
        Ok(())
    }

    fn write_all(&mut self, buf: &[u8]) -> Result<(), LinkError> {
        for &byte in buf {
            nb::block!(embedded_hal_nb::serial::Write::write(&mut self.0, byte))
                .map_err(|_| LinkError::Line)?;
        }
        nb::block!(embedded_hal_nb::serial::Write::flush(&mut self.0)).map_err(|_| LinkError::Line)
    }
}

impl Vcp {
    /// Discards input until none has arrived for [`RESYNC_IDLE_MS`].
    fn drain(&mut self) {
        let idle = RESYNC_IDLE_MS * SYSCLK_MHZ * 1000;
        let mut since = DWT::cycle_count();
        while DWT::cycle_count().wrapping_sub(since) < idle {
            match embedded_hal_nb::serial::Read::read(&mut self.0) {
                Err(nb::Error::WouldBlock) => {}
                // A byte or a line error: the line is not quiet yet.
                _ => since = DWT::cycle_count(),
            }
        }
    }
}

#[entry]
fn main() -> ! {
    let (Some(dp), Some(mut cp)) = (pac::Peripherals::take(), cortex_m::Peripherals::take()) else {
        panic!("peripherals taken twice")
    };
    let mut rcc = dp.RCC.freeze(Config::hsi().sysclk(SYSCLK_MHZ.MHz()));
    let sysclk = rcc.clocks.sysclk().to_MHz();
    if sysclk != SYSCLK_MHZ {
        panic!("the clock tree gave {} MHz, not {}", sysclk, SYSCLK_MHZ);
    }
    cp.DCB.enable_trace();
    cp.DWT.enable_cycle_counter();

    let gpioa = dp.GPIOA.split(&mut rcc);
    let serial = dp
        .USART2
        .serial((gpioa.pa2, gpioa.pa3), BAUD.bps(), &mut rcc)
        .unwrap_or_else(|_| panic!("USART2 cannot run at {} baud", BAUD));
    let mut link = Vcp(serial);

    let model = Model::from_bytes(MODEL).unwrap_or_else(|e| panic!("invalid model: {}", e));
    defmt::info!(
        "bex board: {} MHz, {} baud, model {=str} ({} bytes): obs {}, actions {}, members {}, N {}",
        sysclk,
        BAUD,
        model.task(),
        MODEL.len(),
        model.obs_dim(),
        model.action_dim(),
        model.members(),
        model.selection().candidates
    );
    let Some((controller, server)) =
        cortex_m::singleton!(: (Option<Ctl>, Server) = (Ctl::new(model, 0).ok(), Server::new()))
    else {
        panic!("main entered twice")
    };
    let Some(controller) = controller.as_mut() else {
        panic!("the model does not fit the controller's capacities")
    };
    let mut clock = Cycles { last: 0, high: 0 };
    let mut ticks: u32 = 0;
    loop {
        match server.serve_one(controller, &mut link, &mut clock) {
            Served::Answered => ticks = ticks.wrapping_add(1),
            Served::Stop => {
                defmt::info!("host session ended after {} requests", ticks);
                ticks = 0;
            }
            Served::Broken(e) => {
                defmt::warn!("request {} did not decode ({}): resynchronising", ticks, e);
                link.drain();
            }
            Served::Link(e) => {
                defmt::warn!(
                    "serial line error ({}) at request {}: resynchronising",
                    e,
                    ticks
                );
                link.drain();
            }
        }
    }
}
