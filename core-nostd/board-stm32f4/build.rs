//! Places the linker's memory map, embeds the model (`../firmware/embed_model.rs`, shared with
//! the QEMU firmware, with the push slots' size `BEX_SLOT_BYTES`, default 40 KiB) and fixes the
//! serial line rate (`BEX_BAUD`, default 115200).

use std::{env, fs, path::PathBuf, process};

include!("../firmware/embed_model.rs");

/// The line rate when `BEX_BAUD` is unset: what every serial terminal and the ST-LINK's virtual
/// COM port agree on.
const DEFAULT_BAUD: u32 = 115_200;

/// Each RAM slot when `BEX_SLOT_BYTES` is unset: two of them take 80 KiB of the 128 KiB of SRAM,
/// leaving the rest for the controller (on the stack), the frame buffers and defmt (`src/main.rs`
/// checks at compile time that it all fits).
const DEFAULT_SLOT_BYTES: usize = 40 * 1024;

fn fail(message: String) -> ! {
    eprintln!("error: {message}");
    process::exit(1);
}

fn main() {
    let out = PathBuf::from(env::var_os("OUT_DIR").unwrap_or_else(|| fail("OUT_DIR unset".into())));
    fs::write(out.join("memory.x"), include_bytes!("memory.x"))
        .unwrap_or_else(|e| fail(format!("writing memory.x: {e}")));
    println!("cargo:rustc-link-search={}", out.display());
    println!("cargo:rerun-if-changed=memory.x");
    println!("cargo:rerun-if-changed=../firmware/embed_model.rs");
    embed_model(&out, DEFAULT_SLOT_BYTES).unwrap_or_else(|e| fail(e));

    println!("cargo:rerun-if-env-changed=BEX_BAUD");
    let baud = match env::var("BEX_BAUD") {
        Err(_) => DEFAULT_BAUD,
        Ok(text) => match text.parse::<u32>() {
            // USART2 runs from the 42 MHz APB1 clock with 16x oversampling: 2.625 Mbaud at most.
            Ok(baud) if (1_200..=2_625_000).contains(&baud) => baud,
            _ => fail(format!(
                "BEX_BAUD={text}: give a line rate in baud between 1200 and 2625000 (e.g. 115200, 921600)"
            )),
        },
    };
    fs::write(
        out.join("baud.rs"),
        format!(
            "/// The serial line rate (BEX_BAUD at build time).\npub const BAUD: u32 = {baud};\n"
        ),
    )
    .unwrap_or_else(|e| fail(format!("writing baud.rs: {e}")));
}
