//! Processor-in-the-loop server: [`bex_core::pil`] frames over two semihosting FIFOs.
//!
//! Reads `Request`s from `bex-obs.fifo`, answers each on `bex-act.fifo` (see the protocol in
//! `bex_core::pil`), and exits QEMU with status 0 on `Stop`, non-zero on a broken stream.
#![no_std]
#![no_main]

use bex_core::pil::{ACT_PATH, OBS_PATH};
use bex_firmware::{Fifos, host, serve};
use cortex_m_rt::entry;
use cortex_m_semihosting::hprintln;

#[entry]
fn main() -> ! {
    let (Some(requests), Some(responses)) = (
        host::File::open(OBS_PATH, host::READ),
        host::File::open(ACT_PATH, host::WRITE),
    ) else {
        hprintln!(
            "bex-pil error: cannot open {} and {} in QEMU's working directory",
            OBS_PATH,
            ACT_PATH
        );
        bex_firmware::exit(false)
    };
    serve(&mut Fifos {
        requests,
        responses,
    })
}
