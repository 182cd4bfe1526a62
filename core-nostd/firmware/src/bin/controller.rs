//! The controller firmware: what a user flashes onto the robot, and the size budget's reference
//! (its `.text` must stay within 32 KiB at the default export dims; `core-nostd/tests/controller.rs`
//! checks it).
//!
//! The weights file sits in flash ([`MODEL`]) and is parsed once with [`Model::from_bytes`];
//! every control tick reads the observation from the sensor block, runs one
//! [`bex_core::Controller::act`] and writes the action to the actuator block. Both blocks are
//! plain memory read and written with volatile accesses, as a sensor DMA and an actuator driver
//! see them, so nothing of the tick can be optimised away. Nothing here formats (`core::fmt`
//! would be most of the image): reports are fixed strings, hexadecimal checksums and error
//! codes ([`bex_core::Error::code`]).
//!
//! Under QEMU the plant is simulated: before each tick it writes `Rng::new(OBS_SEED).normal()`
//! per dimension into the sensor block, after it reads the actuator block back into an FNV-1a
//! checksum. It runs `TICKS` ticks in [`Mode::Mean`], then `TICKS` in [`Mode::Bounded`] (mean only
//! for a file without an ensemble), with `bench`'s seeds, prints one line per mode,
//! `bex-controller mode=mean checksum=0x...` (FNV-1a over the bits of every action), and exits
//! with status 0; `bench_host` and the test replay the same ticks on the host.
#![no_std]
#![no_main]

use bex_core::{Error, Mode, Model, Rng};
use bex_firmware::{ACTIONS, Ctl, FNV_OFFSET, MODEL, OBS, exit, fnv1a, say};
use cortex_m_rt::entry;

/// Ticks per mode (`bench`'s warm-up tick plus its 8 measured ones).
const TICKS: u32 = 9;
/// Seed of the simulated plant's observations (`bench`'s).
const OBS_SEED: u64 = 7;
/// Seed of the controller's PRNG (`bench`'s).
const CONTROLLER_SEED: u64 = 0;

/// The memory the sensors and actuators share with the controller.
mod board {
    use super::{ACTIONS, OBS};

    /// Written by the sensors (here the simulated plant), read by the controller.
    #[unsafe(no_mangle)]
    static mut BEX_SENSORS: [f32; OBS] = [0.0; OBS];
    /// Written by the controller, read by the actuators (here the simulated plant).
    #[unsafe(no_mangle)]
    static mut BEX_ACTUATORS: [f32; ACTIONS] = [0.0; ACTIONS];

    /// Reads the sensor block into `obs` (at most `OBS` values).
    pub fn read_sensors(obs: &mut [f32]) {
        let block = &raw const BEX_SENSORS;
        for (i, x) in obs.iter_mut().enumerate().take(OBS) {
            // SAFETY: `i < OBS` stays inside the block; single core, no interrupt touches it.
            *x = unsafe { block.cast::<f32>().add(i).read_volatile() };
        }
    }

    /// The plant's side of [`read_sensors`].
    pub fn write_sensors(obs: &[f32]) {
        let block = &raw mut BEX_SENSORS;
        for (i, &x) in obs.iter().enumerate().take(OBS) {
            // SAFETY: as in `read_sensors`.
            unsafe { block.cast::<f32>().add(i).write_volatile(x) };
        }
    }

    /// Writes `action` (at most `ACTIONS` values) to the actuator block.
    pub fn write_actuators(action: &[f32]) {
        let block = &raw mut BEX_ACTUATORS;
        for (i, &x) in action.iter().enumerate().take(ACTIONS) {
            // SAFETY: `i < ACTIONS` stays inside the block; single core, no interrupt touches it.
            unsafe { block.cast::<f32>().add(i).write_volatile(x) };
        }
    }

    /// The plant's side of [`write_actuators`].
    pub fn read_actuators(action: &mut [f32]) {
        let block = &raw const BEX_ACTUATORS;
        for (i, x) in action.iter_mut().enumerate().take(ACTIONS) {
            // SAFETY: as in `write_actuators`.
            *x = unsafe { block.cast::<f32>().add(i).read_volatile() };
        }
    }
}

/// Reports `error` by its code and leaves QEMU with a failure status.
fn fail(what: &[u8], error: Error) -> ! {
    say::text(b"bex-controller error: ");
    say::text(what);
    say::text(b" (code ");
    // One digit: `Error::code` is 1 to 6.
    say::text(&[b'0' + error.code() % 10]);
    say::text(b")\n");
    exit(false)
}

#[entry]
fn main() -> ! {
    let model = match Model::from_bytes(MODEL) {
        Ok(m) => m,
        Err(e) => fail(b"the weights file does not read", e.into()),
    };
    let (d, a, bounded) = (model.obs_dim(), model.action_dim(), model.members() > 0);
    // In .bss, not on the stack: the controller's buffers are most of the firmware's RAM.
    let controller = cortex_m::singleton!(: Option<Ctl> = None);
    let Some(slot) = controller else { exit(false) };
    let controller = match Ctl::new(model, CONTROLLER_SEED) {
        Ok(c) => slot.insert(c),
        Err(e) => fail(b"the model does not fit the controller", e),
    };

    let mut plant = Rng::new(OBS_SEED);
    let (mut sensed, mut obs) = ([0.0f32; OBS], [0.0f32; OBS]);
    let mut applied = [0.0f32; ACTIONS];
    let modes: &[(Mode, &[u8])] = if bounded {
        &[(Mode::Mean, b"mean"), (Mode::Bounded, b"bounded")]
    } else {
        &[(Mode::Mean, b"mean")]
    };
    for &(mode, name) in modes {
        let mut checksum = FNV_OFFSET;
        for _ in 0..TICKS {
            sensed[..d].iter_mut().for_each(|x| *x = plant.normal());
            board::write_sensors(&sensed[..d]);

            // The control tick.
            board::read_sensors(&mut obs[..d]);
            match controller.act(&obs[..d], mode) {
                Ok(action) => board::write_actuators(action),
                Err(e) => fail(b"tick", e),
            }

            board::read_actuators(&mut applied[..a]);
            checksum = fnv1a(checksum, &applied[..a]);
        }
        say::text(b"bex-controller mode=");
        say::text(name);
        say::text(b" checksum=");
        say::hex(checksum);
        say::text(b"\n");
    }
    exit(true)
}
