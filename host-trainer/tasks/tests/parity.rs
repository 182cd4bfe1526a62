//! Replays Gymnasium 1.4.0's recorded trajectories (`tests/fixtures/gymnasium/<id>.json` in this crate, from
//! `scripts/record-fixtures.sh`) through bex's tasks: same initial state, same actions, and
//! every observation, reward, termination, truncation and info value must agree to 1e-9
//! relative. Linked to the same libmujoco the port is bit-exact, so any difference is a bug; a
//! failure names the id, the first differing step and the field.
use bex_tasks as tasks;
use serde::Deserialize;
use serde::de::{Deserializer, MapAccess, Visitor};
use std::fmt;
use std::path::PathBuf;

const RELATIVE_TOLERANCE: f64 = 1e-9;

#[derive(Deserialize)]
struct Fixture {
    id: String,
    qpos: Vec<f64>,
    qvel: Vec<f64>,
    /// The observation right after `set_state`.
    obs: Vec<f64>,
    actions: Vec<Vec<f32>>,
    steps: Vec<Recorded>,
}

#[derive(Deserialize)]
struct Recorded {
    obs: Vec<f64>,
    reward: f64,
    terminated: bool,
    truncated: bool,
    info: Info,
}

/// Gymnasium's info dict with its key order kept.
struct Info(Vec<(String, f64)>);

impl<'de> Deserialize<'de> for Info {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct Entries;
        impl<'de> Visitor<'de> for Entries {
            type Value = Info;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("an object of numbers")
            }
            fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Info, A::Error> {
                let mut entries = Vec::new();
                while let Some(entry) = map.next_entry()? {
                    entries.push(entry);
                }
                Ok(Info(entries))
            }
        }
        deserializer.deserialize_map(Entries)
    }
}

fn fixture_path(id: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(format!("tests/fixtures/gymnasium/{id}.json"))
}

fn load(id: &str) -> Fixture {
    let path = fixture_path(id);
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| {
        panic!(
            "{}: {e} (record it with scripts/record-fixtures.sh)",
            path.display()
        )
    });
    let fixture: Fixture =
        serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert_eq!(fixture.id, id, "{} holds another task", path.display());
    fixture
}

fn close(ours: f64, gymnasium: f64) -> bool {
    ours == gymnasium
        || (ours - gymnasium).abs() <= RELATIVE_TOLERANCE * ours.abs().max(gymnasium.abs())
}

/// Compares two float vectors, naming the first differing element as `field[i]`.
fn compare_values(field: &str, ours: &[f64], gymnasium: &[f64]) -> Result<(), String> {
    if ours.len() != gymnasium.len() {
        return Err(format!(
            "{field} has {} values, Gymnasium {}",
            ours.len(),
            gymnasium.len()
        ));
    }
    match ours.iter().zip(gymnasium).position(|(&a, &b)| !close(a, b)) {
        Some(i) => Err(format!(
            "{field}[{i}] is {:e}, Gymnasium {:e}",
            ours[i], gymnasium[i]
        )),
        None => Ok(()),
    }
}

fn compare_step(ours: &tasks::Step, gymnasium: &Recorded) -> Result<(), String> {
    compare_values("obs", &ours.obs, &gymnasium.obs)?;
    if !close(ours.reward, gymnasium.reward) {
        return Err(format!(
            "reward is {:e}, Gymnasium {:e}",
            ours.reward, gymnasium.reward
        ));
    }
    if ours.terminated != gymnasium.terminated {
        return Err(format!(
            "terminated is {}, Gymnasium {}",
            ours.terminated, gymnasium.terminated
        ));
    }
    if ours.truncated != gymnasium.truncated {
        return Err(format!(
            "truncated is {}, Gymnasium {}",
            ours.truncated, gymnasium.truncated
        ));
    }
    let our_keys: Vec<&str> = ours.info.iter().map(|(key, _)| *key).collect();
    let keys: Vec<&str> = gymnasium
        .info
        .0
        .iter()
        .map(|(key, _)| key.as_str())
        .collect();
    if our_keys != keys {
        return Err(format!("info keys are {our_keys:?}, Gymnasium {keys:?}"));
    }
    for ((key, ours), (_, gymnasium)) in ours.info.iter().zip(&gymnasium.info.0) {
        if !close(*ours, *gymnasium) {
            return Err(format!(
                "info['{key}'] is {ours:e}, Gymnasium {gymnasium:e}"
            ));
        }
    }
    Ok(())
}

/// Replays `fixture` through a fresh task; the error names the id, the step and the field.
fn replay(fixture: &Fixture) -> Result<(), String> {
    let id = &fixture.id;
    let mut task = tasks::make(id).map_err(|e| e.to_string())?;
    let obs = task
        .set_state(&fixture.qpos, &fixture.qvel)
        .map_err(|e| e.to_string())?;
    compare_values("obs", &obs, &fixture.obs).map_err(|e| format!("{id}, after set_state: {e}"))?;
    for (i, (action, recorded)) in fixture.actions.iter().zip(&fixture.steps).enumerate() {
        let step = task.step(action).map_err(|e| e.to_string())?;
        compare_step(&step, recorded).map_err(|e| format!("{id}, step {i}: {e}"))?;
    }
    Ok(())
}

macro_rules! parity {
    ($($name:ident: $id:literal,)*) => {
        $(
            #[test]
            fn $name() {
                if let Err(difference) = replay(&load($id)) {
                    panic!("differs from Gymnasium: {difference}");
                }
            }
        )*

        #[test]
        fn every_task_has_a_parity_test() {
            assert_eq!(tasks::ids(), [$($id),*]);
        }
    };
}

parity! {
    half_cheetah_v4_matches_gymnasium: "HalfCheetah-v4",
    half_cheetah_v5_matches_gymnasium: "HalfCheetah-v5",
    hopper_v4_matches_gymnasium: "Hopper-v4",
    hopper_v5_matches_gymnasium: "Hopper-v5",
    walker2d_v4_matches_gymnasium: "Walker2d-v4",
    walker2d_v5_matches_gymnasium: "Walker2d-v5",
    ant_v4_matches_gymnasium: "Ant-v4",
    ant_v5_matches_gymnasium: "Ant-v5",
    swimmer_v4_matches_gymnasium: "Swimmer-v4",
    swimmer_v5_matches_gymnasium: "Swimmer-v5",
    inverted_pendulum_v4_matches_gymnasium: "InvertedPendulum-v4",
    inverted_pendulum_v5_matches_gymnasium: "InvertedPendulum-v5",
    inverted_double_pendulum_v4_matches_gymnasium: "InvertedDoublePendulum-v4",
    inverted_double_pendulum_v5_matches_gymnasium: "InvertedDoublePendulum-v5",
}

#[test]
fn fixtures_cover_the_terminations() {
    for &id in tasks::ids() {
        let terminates = !id.starts_with("HalfCheetah") && !id.starts_with("Swimmer");
        let fixture = load(id);
        assert!(
            fixture.steps.len() >= 200,
            "{id}: only {} steps",
            fixture.steps.len()
        );
        let terminated = fixture.steps.iter().any(|s| s.terminated);
        assert_eq!(
            terminated,
            terminates,
            "{id}: a termination is {}expected",
            if terminates { "" } else { "not " }
        );
    }
}

#[test]
fn a_difference_is_reported_with_its_step_and_field() {
    let mut fixture = load("Hopper-v4");
    let obs = &mut fixture.steps[17].obs[3];
    *obs *= 1.0 + 10.0 * RELATIVE_TOLERANCE;
    let error = replay(&fixture).expect_err("a perturbed fixture must not replay");
    assert!(
        error.starts_with("Hopper-v4, step 17: obs[3] is "),
        "{error}"
    );

    let mut fixture = load("Ant-v5");
    fixture.steps[5].info.0[7].1 += 1.0;
    let error = replay(&fixture).expect_err("a perturbed fixture must not replay");
    assert!(
        error.starts_with("Ant-v5, step 5: info['reward_contact'] is "),
        "{error}"
    );
}

/// Model-based value expansion judges predicted observations with `terminated_from_obs`; on
/// Gymnasium's own trajectories it must agree with the real rule (whose inputs it documents as
/// approximated only in corner cases these trajectories do not reach).
#[test]
fn terminated_from_obs_agrees_with_the_recorded_terminations() {
    for &id in tasks::ids() {
        let fixture = load(id);
        let task = tasks::make(id).unwrap();
        for (i, step) in fixture.steps.iter().enumerate() {
            let obs: Vec<f32> = step.obs.iter().map(|&o| o as f32).collect();
            assert_eq!(
                task.terminated_from_obs(&obs),
                step.terminated,
                "{id}, step {i}"
            );
        }
    }
}
