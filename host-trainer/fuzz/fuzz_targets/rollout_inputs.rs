//! `bex rollout`'s inputs: any state file and actions file are a trajectory or an error, never a
//! panic, for every task. The first byte picks the task, the rest is the state file's text, a NUL,
//! and the actions file's text; a state that parses is imposed (or refused) as `--init` does, and
//! up to 64 parsed actions are stepped, on past termination as the command does.
//!
//! Run (needs `cargo install cargo-fuzz` and a nightly toolchain), from `host-trainer/`:
//!
//! ```text
//! cargo +nightly fuzz run rollout_inputs -- -max_total_time=60
//! ```
#![no_main]

use bex::cli::rollout::{parse_actions, parse_state};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((&first, rest)) = data.split_first() else {
        return;
    };
    let ids = bex::tasks::ids();
    let id = ids[usize::from(first) % ids.len()];
    let text = String::from_utf8_lossy(rest);
    let (state, actions) = text.split_once('\0').unwrap_or((&text, ""));
    let mut task = bex::tasks::make(id).expect("every listed task can be made");
    let action_dim = task.info().action_dim;
    match parse_state(state, "state.json") {
        Ok(state) => {
            if task.set_state(&state.qpos, &state.qvel).is_err() {
                return;
            }
        }
        Err(_) => {
            task.reset(Some(u64::from(first)));
        }
    }
    if let Ok(actions) = parse_actions(actions, "actions.csv", action_dim, id) {
        for action in actions.iter().take(64) {
            if task.step(action).is_err() {
                break;
            }
        }
    }
});
