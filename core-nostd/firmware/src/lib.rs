//! Example Cortex-M4 firmware for `bex-core`, run under QEMU's `mps2-an386` board.
//!
//! Owns what a board support layer would: the embedded model, the instruction counter (SysTick),
//! UART0, stack painting, semihosting file I/O and the panic handler. The core itself stays free
//! of all of it (and of `unsafe`); the unsafe here is the semihosting calls, the UART's registers
//! and the stack scan. The PIL loop itself is the core's ([`bex_core::pil::serve`]), shared with
//! the board firmware in `core-nostd/board-stm32f4`.
//!
//! Binaries:
//! - `bench`: a fixed benchmark of ticks in both modes, results printed over semihosting
//!   (parsed by `scripts/bench-core.sh`);
//! - `pil`: the processor-in-the-loop server of [`bex_core::pil`] over two semihosting FIFOs;
//! - `pil-uart`: the same server over UART0 (QEMU `-serial pty`), the transport a board uses;
//! - `mathbench`: libm vs micromath `exp`/`tanh`, accuracy and instructions per call;
//! - `controller`: what a robot runs, one `Controller::act` per tick between a sensor and an
//!   actuator block in memory, with no formatting anywhere (the 32 KiB code budget's reference).
//!
//! Build and run (from this folder; `BEX_MODEL` is a weights file, relative to this folder or
//! absolute, e.g. made with `cargo run -p bex-core --features std --example make_model -- out.bexq`):
//!
//! ```text
//! BEX_MODEL=/abs/model.bexq cargo build --release --bin bench
//! qemu-system-arm -machine mps2-an386 -cpu cortex-m4 -icount shift=0 -nographic \
//!     -semihosting-config enable=on,target=native -kernel target/thumbv7em-none-eabihf/release/bench
//! ```
//!
//! (`cargo run --release --bin bench` does both: the runner is set in `.cargo/config.toml`.)
//! The PIL server is the same with `--bin pil`, started in a directory holding the two FIFOs
//! named in [`bex_core::pil`]; `--bin pil-uart` with `-serial pty` added to QEMU's command line
//! (QEMU prints the pseudo-terminal it opened: `char device redirected to /dev/pts/N`).
//!
//! **Weight pushes** (training sessions, see [`bex_core::pil`]): both PIL binaries receive pushed
//! models into two static RAM slots of [`SLOT_BYTES`] each ([`take_slots`]), set at build time by
//! `BEX_SLOT_BYTES` (default 768 KiB, enough for every model of the board README's table; two of
//! them take 1.5 MiB of QEMU's 4 MiB). A compile-time check fails the build when the slots, the
//! controller and a 64 KiB stack reserve do not fit the RAM. The controller is sized exactly for
//! the embedded model, so a pushed model must have its architecture (same `D` and `A`, hidden
//! widths, members and `N` at most the embedded model's). The controller lives on the stack,
//! inside [`bex_core::pil::serve::run`]; [`Server`] is a static.
#![no_std]

use bex_core::pil::serve::{Clock, Ended, Link, LinkError, Server, run};
use core::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use cortex_m::peripheral::SYST;
use cortex_m::peripheral::syst::SystClkSource;
use cortex_m_rt::exception;
use cortex_m_semihosting::{debug, hprintln};

include!(concat!(env!("OUT_DIR"), "/caps.rs"));

/// The weights file, in flash.
pub static MODEL: &[u8] = include_bytes!(env!("BEX_MODEL_PATH"));

/// The controller sized exactly for [`MODEL`].
pub type Ctl = bex_core::Controller<'static, OBS, HIDDEN, MEMBERS, CANDIDATES, ACTIONS>;

/// Leaves QEMU with a success or failure status.
pub fn exit(success: bool) -> ! {
    debug::exit(if success {
        debug::EXIT_SUCCESS
    } else {
        debug::EXIT_FAILURE
    });
    loop {
        cortex_m::asm::wfi();
    }
}

/// Names where it happened, without `core::fmt`: the panic's message is never read, so nothing is
/// formatted for it. bex-core has no panic path, so in the `controller` binary (which formats
/// nothing else either) this handler is not even linked; it catches the other binaries' own.
#[panic_handler]
fn panic(info: &core::panic::PanicInfo) -> ! {
    match info.location() {
        Some(at) => {
            say::text(b"panic at ");
            say::text(at.file().as_bytes());
            say::text(b":");
            say::decimal(at.line());
            say::text(b"\n");
        }
        None => say::text(b"panic\n"),
    }
    exit(false)
}

/// Semihosting output without `core::fmt` (which would be most of a controller firmware's code):
/// bytes, decimal and hexadecimal numbers, each written as it is.
pub mod say {
    /// Writes `bytes` to the host's standard output (nothing when the host has none).
    #[inline(never)]
    pub fn text(bytes: &[u8]) {
        if let Ok(mut out) = cortex_m_semihosting::hio::hstdout() {
            let _ = out.write_all(bytes);
        }
    }

    /// Writes `value` in decimal.
    pub fn decimal(mut value: u32) {
        let mut digits = [0u8; 10];
        let mut at = digits.len();
        loop {
            at -= 1;
            digits[at] = b'0' + (value % 10) as u8;
            value /= 10;
            if value == 0 {
                break;
            }
        }
        text(&digits[at..]);
    }

    /// Writes `value` as `0x` and eight hexadecimal digits.
    pub fn hex(value: u32) {
        let mut digits = *b"0x00000000";
        for (i, d) in digits[2..].iter_mut().enumerate() {
            let nibble = (value >> (28 - 4 * i)) as u8 & 0xF;
            *d = if nibble < 10 {
                b'0' + nibble
            } else {
                b'a' + nibble - 10
            };
        }
        text(&digits);
    }
}

/// Instruction counting with SysTick.
///
/// Under `-icount shift=0` QEMU advances virtual time by 1 ns per instruction; SysTick counts
/// the core clock, so a count is a fixed number of instructions, measured once at start-up by
/// [`instructions_per_count`] against a sled of `nop`s. Wraps of the 24-bit counter are counted
/// by the SysTick exception.
pub mod counter {
    use super::*;

    static WRAPS: AtomicU32 = AtomicU32::new(0);

    /// Starts SysTick free-running on the core clock.
    pub fn start(mut syst: SYST) {
        syst.set_clock_source(SystClkSource::Core);
        syst.set_reload(0x00FF_FFFF);
        syst.clear_current();
        syst.enable_interrupt();
        syst.enable_counter();
        // Clearing the counter makes it reload on its next clock: wait for that, so the first
        // reading is not taken across the reload.
        while SYST::get_current() == 0 {}
    }

    /// Counts since [`start`].
    pub fn now() -> u64 {
        loop {
            let wraps = WRAPS.load(Ordering::Acquire);
            let value = SYST::get_current();
            if WRAPS.load(Ordering::Acquire) == wraps {
                return (u64::from(wraps) << 24) | u64::from(0x00FF_FFFF - value);
            }
        }
    }

    #[exception]
    fn SysTick() {
        WRAPS.fetch_add(1, Ordering::AcqRel);
    }

    /// Counts taken by `SLED` `nop`s, minus the counts of an empty measurement: the instructions
    /// one count stands for is `SLED / result`.
    pub fn sled_counts() -> (u64, u64) {
        let t0 = now();
        let t1 = now();
        // SAFETY: a sequence of `nop`s touches no memory, registers or flags.
        unsafe {
            core::arch::asm!(
                ".rept 8192",
                "nop",
                ".endr",
                options(nomem, nostack, preserves_flags)
            )
        };
        let t2 = now();
        (8192, (t2 - t1).saturating_sub(t1 - t0))
    }

    /// Instructions per SysTick count (rounded), from [`sled_counts`].
    pub fn instructions_per_count() -> u64 {
        let (nops, counts) = sled_counts();
        (nops + counts / 2).checked_div(counts).unwrap_or(1)
    }
}

/// [`counter`] as the PIL server's clock: instructions (SysTick counts times the instructions
/// one count stands for).
pub struct Instructions {
    per_count: u64,
}

impl Instructions {
    /// Starts SysTick and measures the instructions per count.
    pub fn start(syst: SYST) -> Self {
        counter::start(syst);
        Self {
            per_count: counter::instructions_per_count(),
        }
    }
}

impl Clock for Instructions {
    fn now(&mut self) -> u64 {
        counter::now() * self.per_count
    }
}

/// QEMU `mps2-an386`'s data RAM (`memory.x`).
const RAM_BYTES: usize = 4 * 1024 * 1024;

/// What the stack needs besides the controller: the serve loop's frames, decoded requests and
/// responses and semihosting, measured at 7.8 KiB with [`stack`] painting over a training
/// session (2026-12-24); generous, since QEMU's RAM is.
const STACK_RESERVE: usize = 64 * 1024;

// The two push slots, the controller (built in place in `run`'s frame: the stack's high-water
// mark is the controller plus 7.8 KiB) and the stack's reserve must fit the RAM; a
// `BEX_SLOT_BYTES` too large for the model fails the build here.
const _: () = assert!(
    2 * SLOT_BYTES + core::mem::size_of::<Ctl>() + STACK_RESERVE <= RAM_BYTES,
    "BEX_SLOT_BYTES: two slots, the controller and the stack do not fit QEMU's 4 MiB of RAM"
);

/// The two RAM slots weight pushes are received into ([`SLOT_BYTES`] each, in `.bss`); `None`
/// after the first call.
pub fn take_slots() -> Option<[&'static mut [u8]; 2]> {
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

/// Serves over `link` with [`bex_core::pil::serve::run`]: [`MODEL`] from flash as the initial
/// model (version 0), pushes received into the two [`SLOT_BYTES`] slots of [`take_slots`]
/// (`Hello` reports that size), until the host sends `Stop` (exit status 0) or the stream breaks
/// (a message, then a non-zero status). The controller lives on the stack, inside `run`.
pub fn serve(link: &mut impl Link) -> ! {
    let Some(peripherals) = cortex_m::Peripherals::take() else {
        exit(false)
    };
    let mut clock = Instructions::start(peripherals.SYST);
    let (Some(server), Some(slots)) =
        (cortex_m::singleton!(: Server = Server::new()), take_slots())
    else {
        exit(false)
    };
    let end =
        run::<OBS, HIDDEN, MEMBERS, CANDIDATES, ACTIONS>(server, MODEL, slots, link, &mut clock);
    match end {
        Ended::Stop => exit(true),
        Ended::Broken(e) => hprintln!("bex-pil error: broken frame stream ({})", e),
        Ended::Link(LinkError::Closed) => {
            hprintln!("bex-pil error: request stream closed without Stop")
        }
        Ended::Link(LinkError::Line) => hprintln!("bex-pil error: the link failed"),
        Ended::Initial(e) => hprintln!("bex-pil error: the embedded model: {}", e),
        Ended::Rebuild(e) => hprintln!("bex-pil error: the committed model: {}", e),
    }
    exit(false)
}

/// The two semihosting FIFOs of the `pil` binary as a [`Link`].
pub struct Fifos {
    /// Opened for reading: the host's requests.
    pub requests: host::File,
    /// Opened for writing: our responses.
    pub responses: host::File,
}

impl Link for Fifos {
    fn read_exact(&mut self, buf: &mut [u8]) -> Result<(), LinkError> {
        self.requests.read_exact(buf).ok_or(LinkError::Closed)
    }
    fn write_all(&mut self, buf: &[u8]) -> Result<(), LinkError> {
        self.responses.write_all(buf).ok_or(LinkError::Closed)
    }
}

/// UART0 of `mps2-an386`, an ARM CMSDK APB UART: polled, one byte at a time.
pub mod uart {
    use bex_core::pil::serve::{Link, LinkError};

    /// UART0's registers (the AN386 memory map; QEMU connects it to the first `-serial`).
    const BASE: usize = 0x4000_4000;
    const DATA: usize = BASE;
    const STATE: usize = BASE + 0x04;
    const CTRL: usize = BASE + 0x08;
    const BAUDDIV: usize = BASE + 0x10;
    const STATE_TX_FULL: u32 = 1 << 0;
    const STATE_RX_FULL: u32 = 1 << 1;
    const STATE_RX_OVERRUN: u32 = 1 << 3;
    const CTRL_TX_RX_ENABLE: u32 = 0b11;

    fn read(register: usize) -> u32 {
        // SAFETY: an aligned device register of UART0, always mapped on this machine.
        unsafe { core::ptr::read_volatile(register as *const u32) }
    }

    fn write(register: usize, value: u32) {
        // SAFETY: as in `read`; the UART has no other owner in these binaries.
        unsafe { core::ptr::write_volatile(register as *mut u32, value) }
    }

    /// UART0, enabled for both directions.
    pub struct Uart0(());

    impl Uart0 {
        /// Enables the transmitter and receiver. The baud divisor is the smallest the CMSDK UART
        /// accepts (16); QEMU does not model the line rate.
        pub fn enable() -> Self {
            write(BAUDDIV, 16);
            write(CTRL, CTRL_TX_RX_ENABLE);
            Self(())
        }
    }

    impl Link for Uart0 {
        fn read_exact(&mut self, buf: &mut [u8]) -> Result<(), LinkError> {
            for byte in buf {
                loop {
                    let state = read(STATE);
                    if state & STATE_RX_OVERRUN != 0 {
                        return Err(LinkError::Line);
                    }
                    if state & STATE_RX_FULL != 0 {
                        break;
                    }
                }
                *byte = read(DATA) as u8;
            }
            Ok(())
        }

        fn write_all(&mut self, buf: &[u8]) -> Result<(), LinkError> {
            for &byte in buf {
                while read(STATE) & STATE_TX_FULL != 0 {}
                write(DATA, u32::from(byte));
            }
            Ok(())
        }
    }
}

/// Stack high-water mark by painting: fill the unused stack with a pattern, run, then find the
/// lowest word that changed.
pub mod stack {
    const PAINT: u32 = 0x5AA5_C33C;
    /// How far below the current stack pointer to paint (and so the largest usage measured).
    const DEPTH: usize = 64 * 1024;

    unsafe extern "C" {
        static _stack_start: u32;
        static _stack_end: u32;
    }

    fn bounds() -> (usize, usize) {
        let top = &raw const _stack_start as usize;
        let end = &raw const _stack_end as usize;
        (end.max(top.saturating_sub(DEPTH)), top)
    }

    /// Paints from the bottom of the measured region up to just below the current frame.
    #[inline(never)]
    pub fn paint() {
        let (bottom, _) = bounds();
        let sp = cortex_m::register::msp::read() as usize;
        let mut p = (bottom + 3) & !3;
        while p + 256 < sp {
            // SAFETY: [bottom, sp - 256) is stack memory below every live frame.
            unsafe { core::ptr::write_volatile(p as *mut u32, PAINT) };
            p += 4;
        }
    }

    /// Bytes of stack ever used since [`paint`] (measured from the top of the stack).
    pub fn high_water() -> usize {
        let (bottom, top) = bounds();
        let mut p = (bottom + 3) & !3;
        // SAFETY: reads of the stack region, which is always mapped.
        while p < top && unsafe { core::ptr::read_volatile(p as *const u32) } == PAINT {
            p += 4;
        }
        top - p
    }
}

/// Host files through ARM semihosting (`SYS_OPEN`, `SYS_READ`, `SYS_WRITE`).
pub mod host {
    use cortex_m_semihosting::{nr, syscall};

    /// An open host file.
    pub struct File(usize);

    /// Open for reading, binary.
    pub const READ: usize = nr::open::R_BINARY;
    /// Open for writing (truncating), binary.
    pub const WRITE: usize = nr::open::W_TRUNC_BINARY;

    impl File {
        /// Opens `path` (relative to QEMU's working directory) with `mode`.
        pub fn open(path: &str, mode: usize) -> Option<Self> {
            let mut name = [0u8; 128];
            let bytes = path.as_bytes();
            name.get_mut(..bytes.len())?.copy_from_slice(bytes);
            if bytes.len() >= name.len() {
                return None;
            }
            // SAFETY: `name` is NUL-terminated and outlives the call; the length excludes the NUL.
            let fd = unsafe { syscall!(OPEN, name.as_ptr(), mode, bytes.len()) };
            if fd as isize == -1 {
                None
            } else {
                Some(Self(fd))
            }
        }

        /// Fills `buf` completely; `None` on end of file or error.
        pub fn read_exact(&self, buf: &mut [u8]) -> Option<()> {
            let mut done = 0;
            while done < buf.len() {
                let rest = &mut buf[done..];
                // SAFETY: the host writes at most `rest.len()` bytes into `rest`.
                let not_read = unsafe { syscall!(READ, self.0, rest.as_mut_ptr(), rest.len()) };
                let read = rest.len().checked_sub(not_read)?;
                if read == 0 {
                    return None;
                }
                done += read;
            }
            Some(())
        }

        /// Writes all of `buf`.
        pub fn write_all(&self, buf: &[u8]) -> Option<()> {
            let mut done = 0;
            while done < buf.len() {
                let rest = &buf[done..];
                // SAFETY: the host reads at most `rest.len()` bytes from `rest`.
                let not_written = unsafe { syscall!(WRITE, self.0, rest.as_ptr(), rest.len()) };
                let written = rest.len().checked_sub(not_written)?;
                if written == 0 {
                    return None;
                }
                done += written;
            }
            Some(())
        }
    }
}

/// FNV-1a over the bits of every action, so host and target runs compare with one number.
pub fn fnv1a(hash: u32, values: &[f32]) -> u32 {
    values
        .iter()
        .flat_map(|v| v.to_bits().to_le_bytes())
        .fold(hash, |h, b| (h ^ u32::from(b)).wrapping_mul(0x0100_0193))
}

/// FNV-1a's starting value.
pub const FNV_OFFSET: u32 = 0x811C_9DC5;
