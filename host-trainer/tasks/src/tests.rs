//! The task contract beyond Gymnasium parity (which `tests/parity.rs` checks): errors, the
//! episode clock, seeded resets and the facts in `TaskInfo`.
use super::*;

#[test]
fn an_unknown_id_is_an_error_listing_every_known_id() {
    let Err(error) = make("Hopper-v3") else {
        panic!("Hopper-v3 must not exist")
    };
    let message = error.to_string();
    assert!(message.starts_with("unknown task 'Hopper-v3'"), "{message}");
    for id in ids() {
        assert!(message.contains(id), "{message} lacks {id}");
    }
}

#[test]
fn task_info_has_gymnasiums_spaces_and_timing() {
    // (id, obs_dim, action_dim, dt, frame_skip, |action bound|) from Gymnasium 1.4.0.
    let expected = [
        ("HalfCheetah-v4", 17, 6, 0.05, 5, 1.0),
        ("HalfCheetah-v5", 17, 6, 0.05, 5, 1.0),
        ("Hopper-v4", 11, 3, 0.008, 4, 1.0),
        ("Hopper-v5", 11, 3, 0.008, 4, 1.0),
        ("Walker2d-v4", 17, 6, 0.008, 4, 1.0),
        ("Walker2d-v5", 17, 6, 0.008, 4, 1.0),
        ("Ant-v4", 27, 8, 0.05, 5, 1.0),
        ("Ant-v5", 105, 8, 0.05, 5, 1.0),
        ("Swimmer-v4", 8, 2, 0.04, 4, 1.0),
        ("Swimmer-v5", 8, 2, 0.04, 4, 1.0),
        ("InvertedPendulum-v4", 4, 1, 0.04, 2, 3.0),
        ("InvertedPendulum-v5", 4, 1, 0.04, 2, 3.0),
        ("InvertedDoublePendulum-v4", 11, 1, 0.05, 5, 1.0),
        ("InvertedDoublePendulum-v5", 9, 1, 0.05, 5, 1.0),
    ];
    assert_eq!(expected.map(|e| e.0), IDS);
    for (id, obs_dim, action_dim, dt, frame_skip, bound) in expected {
        let mut task = make(id).unwrap();
        let info = task.info().clone();
        assert_eq!(info.id, id);
        assert_eq!(
            (info.obs_dim, info.action_dim, info.frame_skip),
            (obs_dim, action_dim, frame_skip),
            "{id}"
        );
        assert!((info.dt - dt).abs() < 1e-12, "{id}: dt {}", info.dt);
        assert_eq!(info.max_episode_steps, 1000, "{id}");
        assert_eq!(info.action_low, vec![-bound; action_dim], "{id}");
        assert_eq!(info.action_high, vec![bound; action_dim], "{id}");
        assert_eq!(task.reset(Some(0)).len(), obs_dim, "{id}");
        assert_eq!(
            task.step(&vec![0.0; action_dim]).unwrap().obs.len(),
            obs_dim,
            "{id}"
        );
    }
}

#[test]
fn an_action_of_the_wrong_width_is_an_error() {
    let mut task = make("HalfCheetah-v4").unwrap();
    let error = task.step(&[0.0; 5]).unwrap_err();
    assert_eq!(
        error.to_string(),
        "HalfCheetah-v4 takes actions of 6 values, got 5"
    );
}

#[test]
fn a_non_finite_action_is_an_error() {
    let mut task = make("Hopper-v4").unwrap();
    let error = task.step(&[0.0, f32::NAN, 0.0]).unwrap_err();
    assert!(
        matches!(error, TaskError::NonFiniteAction { index: 1, .. }),
        "{error}"
    );
}

#[test]
fn a_state_of_the_wrong_width_or_not_finite_is_an_error() {
    let mut task = make("Hopper-v4").unwrap();
    let error = task.set_state(&[0.0; 5], &[0.0; 6]).unwrap_err();
    assert_eq!(error.to_string(), "Hopper-v4 has 6 qpos values, got 5");
    let error = task
        .set_state(&[0.0; 6], &[0.0, 0.0, f64::INFINITY, 0.0, 0.0, 0.0])
        .unwrap_err();
    assert!(
        matches!(
            error,
            TaskError::NonFiniteState {
                what: "qvel",
                index: 2,
                ..
            }
        ),
        "{error}"
    );
}

#[test]
fn episodes_are_truncated_after_1000_steps_and_reset_restarts_the_clock() {
    let mut task = make("InvertedPendulum-v5").unwrap();
    for episode in 0..2 {
        task.reset(Some(episode));
        for i in 1..=1000 {
            // The pendulum falls and the episode terminates; stepping on is allowed, and the
            // time limit counts on regardless.
            let step = task.step(&[3.0]).unwrap();
            assert_eq!(step.truncated, i == 1000, "episode {episode}, step {i}");
        }
    }
}

#[test]
fn set_state_restarts_the_clock() {
    let mut task = make("Swimmer-v4").unwrap();
    task.reset(Some(0));
    for _ in 0..999 {
        task.step(&[0.0, 0.0]).unwrap();
    }
    task.set_state(&[0.0; 5], &[0.0; 5]).unwrap();
    assert!(!task.step(&[0.0, 0.0]).unwrap().truncated);
}

#[test]
fn resets_with_the_same_seed_are_identical_and_other_seeds_differ() {
    let mut task = make("Ant-v4").unwrap();
    let first = task.reset(Some(7));
    let continued = task.reset(None);
    assert_eq!(task.reset(Some(7)), first);
    assert_ne!(task.reset(Some(8)), first);
    assert_ne!(continued, first, "an unseeded reset continues the stream");
}

#[test]
fn reset_noise_stays_within_gymnasiums_bounds() {
    // Hopper: qpos0 + U(-0.005, 0.005), qvel U(-0.005, 0.005).
    let mut task = make("Hopper-v4").unwrap();
    let qpos0 = task.data.model().qpos0().to_vec();
    for seed in 0..20 {
        task.reset(Some(seed));
        let qpos_noise = task.qpos().iter().zip(&qpos0).map(|(q, q0)| q - q0);
        for noise in qpos_noise.chain(task.qvel().iter().copied()) {
            assert!(noise.abs() < 0.005 + 1e-15, "seed {seed}: {noise}");
        }
    }
}

#[test]
fn normal_reset_noise_has_gymnasiums_scale() {
    // HalfCheetah: qvel = 0.1 * N(0, 1); the sample deviation of 9 x 200 draws is within 10%.
    let mut task = make("HalfCheetah-v4").unwrap();
    let draws: Vec<f64> = (0..200)
        .flat_map(|seed| {
            task.reset(Some(seed));
            task.qvel().to_vec()
        })
        .collect();
    let deviation = (draws.iter().map(|v| v * v).sum::<f64>() / draws.len() as f64).sqrt();
    assert!((deviation - 0.1).abs() < 0.01, "deviation {deviation}");
}

#[test]
fn the_terminating_step_pays_the_healthy_reward_in_v4_but_not_in_v5() {
    // Hopper upright but tilted past the healthy angle: the first step terminates.
    for (id, survive) in [("Hopper-v4", 1.0), ("Hopper-v5", 0.0)] {
        let mut task = make(id).unwrap();
        let mut qpos = task.data.model().qpos0().to_vec();
        qpos[2] = 0.3;
        task.set_state(&qpos, &[0.0; 6]).unwrap();
        let step = task.step(&[0.0; 3]).unwrap();
        assert!(step.terminated, "{id}");
        let forward = (task.qpos()[0] - qpos[0]) / task.info().dt;
        assert_eq!(step.reward, forward + survive, "{id}");
    }
}

#[test]
fn a_task_can_move_to_another_thread() {
    fn assert_send<T: Send>() {}
    assert_send::<Task>();
    let mut task = make("Swimmer-v5").unwrap();
    let obs = std::thread::spawn(move || task.reset(Some(1)))
        .join()
        .unwrap();
    assert_eq!(obs.len(), 8);
}
