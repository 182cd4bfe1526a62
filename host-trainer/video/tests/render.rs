//! Headless rendering of every task, and what a recorded GIF holds.
use bex_video::{Actor, CameraChoice, Options, Overlay, Panel, Quality, Renderer, VideoError};
use std::path::Path;

/// A bang-bang open-loop actor: every actuator at alternating ends of its range, so every body
/// moves within a few steps.
struct Shake {
    width: usize,
    t: usize,
}

impl Actor for Shake {
    fn reset(&mut self, _seed: u64) -> Result<(), String> {
        self.t = 0;
        Ok(())
    }

    fn act(&mut self, _obs: &[f32]) -> Result<Vec<f32>, String> {
        self.t += 1;
        let sign = if (self.t / 4).is_multiple_of(2) {
            1.0
        } else {
            -1.0
        };
        Ok((0..self.width)
            .map(|i| if i % 2 == 0 { sign } else { -sign })
            .collect())
    }
}

/// Zero actions: the bodies settle slowly, so short episodes run their full length.
struct Still(usize);

impl Actor for Still {
    fn reset(&mut self, _seed: u64) -> Result<(), String> {
        Ok(())
    }

    fn act(&mut self, _obs: &[f32]) -> Result<Vec<f32>, String> {
        Ok(vec![0.0; self.0])
    }
}

/// Distinct colours (5 bits a channel) and the fraction of pixels not of the commonest colour: a
/// blank or one-colour frame has one colour and nothing off it.
fn richness(rgb: &[u8]) -> (usize, f64) {
    let mut counts = vec![0usize; 1 << 15];
    for p in rgb.chunks_exact(3) {
        counts[(usize::from(p[0] >> 3) << 10)
            | (usize::from(p[1] >> 3) << 5)
            | usize::from(p[2] >> 3)] += 1;
    }
    let n = rgb.len() / 3;
    let modal = counts.iter().max().copied().unwrap_or(0);
    (
        counts.iter().filter(|&&c| c > 0).count(),
        (n - modal) as f64 / n as f64,
    )
}

#[test]
fn every_task_renders_frames_that_are_not_blank_and_move() {
    // Both qualities on alternate tasks: each preset renders every family at least once.
    for (i, &id) in bex_tasks::ids().iter().enumerate() {
        let quality = if i % 2 == 0 {
            Quality::Fast
        } else {
            Quality::Full
        };
        let mut task = bex_tasks::make(id).unwrap();
        let mut renderer = Renderer::new(&task, 96, 96, &CameraChoice::Default, quality).unwrap();
        task.reset(Some(0));
        renderer.start(&task);
        let first = renderer
            .render(&task, &Overlay::default())
            .unwrap()
            .to_vec();
        assert_eq!(first.len(), 96 * 96 * 3);
        let (colours, off_modal) = richness(&first);
        assert!(
            colours >= 8 && off_modal > 0.005,
            "{id}: a blank frame ({colours} colours, {:.1} % off the commonest)",
            100.0 * off_modal
        );
        let mut shake = Shake {
            width: task.info().action_dim,
            t: 0,
        };
        let mut frames = vec![first];
        for _ in 0..3 {
            for _ in 0..8 {
                let action = shake.act(&[]).unwrap();
                task.step(&action).unwrap();
            }
            frames.push(
                renderer
                    .render(&task, &Overlay::default())
                    .unwrap()
                    .to_vec(),
            );
        }
        for pair in frames.windows(2) {
            let differing = pair[0]
                .chunks_exact(3)
                .zip(pair[1].chunks_exact(3))
                .filter(|(a, b)| a != b)
                .count();
            assert!(
                differing > 20,
                "{id}: consecutive frames differ in only {differing} pixels"
            );
        }
    }
}

#[test]
fn the_overlay_draws_text() {
    let mut task = bex_tasks::make("Hopper-v4").unwrap();
    let mut renderer =
        Renderer::new(&task, 200, 160, &CameraChoice::Default, Quality::Fast).unwrap();
    task.reset(Some(0));
    renderer.start(&task);
    let plain = renderer
        .render(&task, &Overlay::default())
        .unwrap()
        .to_vec();
    let overlay = Overlay {
        lines: vec![
            ("step".into(), "12".into()),
            ("return".into(), "3.4".into()),
        ],
        title: Some("run".into()),
    };
    let text = renderer.render(&task, &overlay).unwrap().to_vec();
    assert_eq!((renderer.width(), renderer.height()), (200, 160));
    // The overlay sits in the top-left corner: the rows there change, the bottom rows do not.
    let row = 200 * 3;
    assert_ne!(plain[..40 * row], text[..40 * row]);
    assert_eq!(plain[120 * row..], text[120 * row..]);
}

fn decode_frames(path: &Path) -> (u16, u16, usize, Vec<u16>) {
    let mut options = gif::DecodeOptions::new();
    options.set_color_output(gif::ColorOutput::Indexed);
    let mut decoder = options
        .read_info(std::fs::File::open(path).unwrap())
        .unwrap();
    let (w, h) = (decoder.width(), decoder.height());
    let mut delays = Vec::new();
    while let Some(frame) = decoder.read_next_frame().unwrap() {
        // Each frame is the rectangle that changed, inside the canvas.
        assert!(frame.left + frame.width <= w && frame.top + frame.height <= h);
        delays.push(frame.delay);
    }
    (w, h, delays.len(), delays)
}

#[test]
fn a_gif_decodes_to_the_frames_recorded() {
    let dir = std::env::temp_dir().join(format!("bex-video-gif-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("ip.gif");
    let panel = Panel {
        task: "InvertedPendulum-v4".into(),
        title: Some("shake".into()),
        mode: "zero".into(),
        actor: Box::new(Still(1)),
    };
    let options = Options {
        width: 64,
        height: 48,
        max_steps: Some(8),
        ..Options::default()
    };
    let recording = bex_video::record(vec![panel], &options, &out).unwrap();
    // InvertedPendulum: dt 0.04 s, render_fps 25: one frame a step, and the reset state.
    assert_eq!(recording.fps, 25.0);
    assert_eq!(recording.frames, 9);
    let (w, h, frames, delays) = decode_frames(&out);
    assert_eq!((w, h), (64, 48));
    assert_eq!(frames, 9);
    assert!(delays.iter().all(|&d| d == 4), "{delays:?}");
    let leftovers: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(leftovers, [std::ffi::OsString::from("ip.gif")]);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_grid_puts_panels_side_by_side_and_a_gif_clock_keeps_time() {
    let dir = std::env::temp_dir().join(format!("bex-video-grid-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("grid.gif");
    let panels = (0..3)
        .map(|i| Panel {
            task: "Hopper-v4".into(),
            title: Some(format!("p{i}")),
            mode: "open loop".into(),
            actor: Box::new(Still(3)) as Box<dyn Actor>,
        })
        .collect();
    let options = Options {
        width: 40,
        height: 30,
        max_steps: Some(25),
        ..Options::default()
    };
    let recording = bex_video::record(panels, &options, &out).unwrap();
    // Three panels: two columns, two rows. Hopper renders at 125 fps; a GIF at 50: 25 steps of
    // 8 ms are 0.2 s, frames at 0, 20, ..., 200 ms.
    assert_eq!((recording.width, recording.height), (80, 60));
    assert_eq!(recording.fps, 50.0);
    let (w, h, frames, delays) = decode_frames(&out);
    assert_eq!((w, h, frames as u64), (80, 60, recording.frames));
    assert_eq!(frames, 11);
    assert!(delays.iter().all(|&d| d == 2), "{delays:?}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_sizes_cameras_and_outputs_are_one_message_and_leave_no_file() {
    let dir = std::env::temp_dir().join(format!("bex-video-bad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("x.gif");
    let panel = || Panel {
        task: "Hopper-v4".into(),
        title: None,
        mode: "open loop".into(),
        actor: Box::new(Shake { width: 3, t: 0 }),
    };
    let small = Options {
        width: 32,
        height: 32,
        max_steps: Some(2),
        ..Options::default()
    };
    let avi = dir.join("x.avi");
    let cases: Vec<(Options, &Path, &str)> = vec![
        (
            Options {
                width: 0,
                ..small.clone()
            },
            &out,
            "1 to 4096",
        ),
        (
            Options {
                height: 100_000,
                ..small.clone()
            },
            &out,
            "1 to 4096",
        ),
        (
            Options {
                camera: CameraChoice::parse("nope"),
                ..small.clone()
            },
            &out,
            "no camera 'nope'",
        ),
        (
            Options {
                fps: Some(0.0),
                ..small.clone()
            },
            &out,
            "frame rate",
        ),
        (
            Options {
                fps: Some(125.0),
                ..small.clone()
            },
            &out,
            "at most 50",
        ),
        (
            small.clone(),
            Path::new("/nonexistent/dir/x.gif"),
            "does not exist",
        ),
        (small.clone(), &avi, ".gif or .mp4"),
    ];
    for (options, path, expected) in cases {
        let error: VideoError = bex_video::record(vec![panel()], &options, path).unwrap_err();
        assert!(error.to_string().contains(expected), "{error}");
        assert_eq!(
            std::fs::read_dir(&dir).unwrap().count(),
            0,
            "{error}: a file was left"
        );
    }
    // A named camera of the model file works (hopper.xml's `track`).
    let named = Options {
        camera: CameraChoice::parse("track"),
        ..small
    };
    bex_video::record(vec![panel()], &named, &out).unwrap();
    assert!(out.is_file());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn every_task_records_a_gif_of_the_right_length() {
    let dir = std::env::temp_dir().join(format!("bex-video-all-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for &id in bex_tasks::ids() {
        let info = bex_tasks::make(id).unwrap().info().clone();
        let out = dir.join(format!("{id}.gif"));
        let panel = Panel {
            task: id.into(),
            title: Some(id.into()),
            mode: "zero".into(),
            actor: Box::new(Still(info.action_dim)),
        };
        let steps = 5;
        let options = Options {
            width: 40,
            height: 32,
            max_steps: Some(steps),
            ..Options::default()
        };
        let recording = bex_video::record(vec![panel], &options, &out).unwrap();
        assert_eq!(recording.panels[0].steps, [steps], "{id}");
        // A frame at every 1/fps of simulated time from the reset on, and the last state.
        let fps = (1.0 / info.dt).round().min(50.0);
        let span = steps as f64 * info.dt * fps;
        let expected = span.floor() as usize + 1 + usize::from(span.fract() > 1e-6);
        let (_, _, frames, _) = decode_frames(&out);
        assert_eq!(frames, expected, "{id}: fps {fps}, dt {}", info.dt);
        assert_eq!(frames as u64, recording.frames, "{id}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
