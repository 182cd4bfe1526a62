//! Processor-in-the-loop server: [`bex_core::pil`] frames over the board's UART0.
//!
//! The same loop as `pil`, over the serial line a real board uses, so the host's serial
//! transport (`firmware-sim --hil`) can be tested without one: run it under QEMU with
//! `-serial pty` and point `firmware-sim --hil` at the pseudo-terminal QEMU names. Exits QEMU
//! with status 0 on `Stop`, non-zero on a broken stream.
#![no_std]
#![no_main]

use bex_firmware::{serve, uart::Uart0};
use cortex_m_rt::entry;

#[entry]
fn main() -> ! {
    serve(&mut Uart0::enable())
}
