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
//! drained until the line has been idle for [`RESYNC_IDLE_MS`], and serving resumes. Each session
//! (each call of [`bex_core::pil::serve::run`]) starts again on the flash model at version 0
//! with the sampler seeded 0: a host that pushed weights pushes them again in its next session.
//!
//! Weight pushes (training sessions) are received into two RAM slots of [`SLOT_BYTES`] each
//! (`BEX_SLOT_BYTES` at build time, default 40 KiB); the controller lives on the stack inside
//! `run`. A compile-time check fails the build when the slots, the controller and a stack reserve
//! do not fit the 128 KiB of SRAM.
//!
//! Build and flash (from this folder, board on USB, `probe-rs` installed):
//!
//! ```text
//! BEX_MODEL=/abs/model.bexq cargo run --release      # flash, run, print the defmt log
//! firmware-sim --model /abs/model.bexq --hil /dev/ttyACM0
//! ```
#![no_std]
#![no_main]

use bex_core::pil::serve::{Clock, Ended, Link, LinkError, Server, run};
use bex_core::{Controller, Model};
use core::sync::atomic::{AtomicBool, Ordering};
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

/// SRAM1 + SRAM2 (`memory.x`).
const RAM_BYTES: usize = 128 * 1024;

/// What the stack and the statics need besides the slots and the controller: the server's
/// frame buffers (2 KiB, static), defmt's RTT buffer (1 KiB) and the serve loop's stack besides
/// the controller (7.8 KiB measured by stack painting under QEMU, `../firmware`'s `pil`, over a
/// training session; 2026-12-24), with room for the HAL's and defmt's frames.
const RESERVE: usize = 16 * 1024;

// The two push slots, the controller (built in place in `run`'s frame) and the reserve must fit
// the SRAM; a `BEX_SLOT_BYTES` too large for the model fails the build here.
const _: () = assert!(
    2 * SLOT_BYTES + core::mem::size_of::<Ctl>() + RESERVE <= RAM_BYTES,
    "BEX_SLOT_BYTES: two slots, the controller and the stack do not fit the 128 KiB of SRAM"
);

/// The two RAM slots weight pushes are received into ([`SLOT_BYTES`] each, in `.bss`); `None`
/// after the first call.
fn take_slots() -> Option<[&'static mut [u8]; 2]> {
    static TAKEN: AtomicBool = AtomicBool::new(false);
    static mut SLOTS: [[u8; SLOT_BYTES]; 2] = [[0; SLOT_BYTES]; 2];
    if TAKEN.swap(true, Ordering::AcqRel) {
        return None;
    }
    // SAFETY: `TAKEN` lets this line run once, so this is the only reference ever made to
    // `SLOTS`, and it lives as long as the program.
    let [first, second] = unsafe { (&raw mut SLOTS).as_mut() }?;
    Some([first, second])
}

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
    let (Some(server), Some([first, second])) =
        (cortex_m::singleton!(: Server = Server::new()), take_slots())
    else {
        panic!("main entered twice")
    };
    defmt::info!("push slots: 2 x {} bytes", SLOT_BYTES);
    let mut clock = Cycles { last: 0, high: 0 };
    loop {
        let slots = [&mut first[..], &mut second[..]];
        let end = run::<OBS, HIDDEN, MEMBERS, CANDIDATES, ACTIONS>(
            server, MODEL, slots, &mut link, &mut clock,
        );
        let version = server.version();
        match end {
            Ended::Stop => defmt::info!("host session ended (model version {})", version),
            Ended::Broken(e) => {
                defmt::warn!("a request did not decode ({}): resynchronising", e);
                link.drain();
            }
            Ended::Link(e) => {
                defmt::warn!("serial line error ({}): resynchronising", e);
                link.drain();
            }
            Ended::Initial(e) => panic!("the flash model cannot run: {}", e),
            Ended::Rebuild(e) => panic!("the committed model cannot run: {}", e),
        }
    }
}
