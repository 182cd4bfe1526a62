//! Videos of policies on the MuJoCo tasks, rendered headless: MuJoCo's own renderer on an EGL or
//! OSMesa context (no window, no X server), encoded to an animated GIF or, through Debian's
//! `ffmpeg`, an MP4.
//!
//! [`record`] runs episodes of one or more policies ("panels") on their tasks from the same
//! episode seeds, in lockstep, and writes them as one video: a grid of panels, each with an
//! overlay of the step, the return so far and the policy's mode. `bex record` (runs, `.bexq`,
//! `.bexf`) and `firmware-sim --record` (the closed loop it ran, replayed) both call it; this
//! crate has no libtorch, so firmware-sim stays free of it.
//!
//! Modules: [`gl`] (the headless context), [`render`] (MuJoCo's renderer, one task),
//! [`camera`] (Gymnasium's cameras), [`encode`] (GIF, MP4, atomic output), [`policy`] (what
//! drives a panel).
pub mod camera;
pub mod encode;
pub mod gl;
pub mod policy;
pub mod render;

pub use camera::CameraChoice;
pub use encode::Format;
pub use policy::{Actor, ModelFile, Replay};
pub use render::{MAX_SIDE, Overlay, Quality, Renderer};

use bex_tasks::Task;
use std::fmt;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// What can go wrong making a video; each is one line for the user.
#[derive(Debug)]
pub enum VideoError {
    /// No headless GL context could be made.
    Gl(String),
    /// A width or height of 0 or past [`MAX_SIDE`] (or a grid too large to encode).
    Size { width: u32, height: u32 },
    /// `--camera` names no camera of the task.
    Camera(String),
    /// A frame rate that is not a positive number, or too fast for the format.
    Fps(String),
    /// The output path cannot take the video.
    Output { path: PathBuf, reason: String },
    /// MP4 asked for, ffmpeg missing.
    NoFfmpeg { program: PathBuf },
    /// The encoder failed.
    Encode(String),
    /// A model file that is missing, unreadable or corrupt.
    Model { path: PathBuf, reason: String },
    /// The task failed (unknown id, bad action, ...).
    Task(bex_tasks::TaskError),
    /// A policy refused a step.
    Policy {
        panel: String,
        step: usize,
        reason: String,
    },
    /// Anything else the caller wants to stop a recording with.
    Other(String),
}

impl fmt::Display for VideoError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Gl(m) => write!(f, "cannot render headless: {m}"),
            Self::Size { width, height } => write!(
                f,
                "a video of {width} x {height} pixels: each side must be 1 to {MAX_SIDE} pixels"
            ),
            Self::Camera(m) | Self::Fps(m) | Self::Encode(m) | Self::Other(m) => f.write_str(m),
            Self::Output { path, reason } => write!(f, "cannot write {}: {reason}", path.display()),
            Self::NoFfmpeg { program } => write!(
                f,
                "MP4 output needs ffmpeg, and `{}` is not there (apt-get install ffmpeg, as scripts/setup.sh \
                 does); a .gif needs nothing else",
                program.display()
            ),
            Self::Model { path, reason } => write!(f, "{}: {reason}", path.display()),
            Self::Task(e) => write!(f, "{e}"),
            Self::Policy {
                panel,
                step,
                reason,
            } => write!(f, "{panel}, step {step}: {reason}"),
        }
    }
}

impl std::error::Error for VideoError {}

impl From<bex_tasks::TaskError> for VideoError {
    fn from(e: bex_tasks::TaskError) -> Self {
        Self::Task(e)
    }
}

/// One policy's place in the video.
pub struct Panel<'a> {
    /// The Gymnasium id it runs on.
    pub task: String,
    /// Drawn top right (a run's name); `None` draws nothing there.
    pub title: Option<String>,
    /// Drawn in the overlay: `deterministic`, `exploring (sac-be)`, `int8 mean`, ...
    pub mode: String,
    pub actor: Box<dyn Actor + 'a>,
}

/// How the video is made.
#[derive(Clone, Debug)]
pub struct Options {
    /// One panel's size in pixels.
    pub width: u32,
    pub height: u32,
    /// Frames per second of video time; `None`: the task's `render_fps` (round(1 / dt)), at most
    /// 50 for a GIF.
    pub fps: Option<f64>,
    pub camera: CameraChoice,
    /// Episode k resets every panel with `seed + k`.
    pub seed: u64,
    pub episodes: u64,
    /// Steps per episode at most (default: the task's time limit).
    pub max_steps: Option<usize>,
    /// Draw the step / return / mode overlay.
    pub overlay: bool,
    pub quality: Quality,
}

impl Default for Options {
    fn default() -> Self {
        Self {
            width: 480,
            height: 480,
            fps: None,
            camera: CameraChoice::Default,
            seed: 0,
            episodes: 1,
            max_steps: None,
            overlay: true,
            quality: Quality::Fast,
        }
    }
}

/// One panel's episodes.
#[derive(Clone, Debug)]
pub struct PanelResult {
    pub title: Option<String>,
    pub task: String,
    pub returns: Vec<f64>,
    pub steps: Vec<usize>,
    pub terminated: Vec<bool>,
}

/// What [`record`] wrote.
#[derive(Clone, Debug)]
pub struct Recording {
    pub path: PathBuf,
    pub format: Format,
    pub frames: u64,
    pub fps: f64,
    /// The whole frame (the grid).
    pub width: u32,
    pub height: u32,
    pub backend: &'static str,
    pub panels: Vec<PanelResult>,
    /// Seconds in MuJoCo's renderer (scene, draw, read back) and in the encoder (its own
    /// thread, overlapping the rendering).
    pub render_seconds: f64,
    pub encode_seconds: f64,
    pub total_seconds: f64,
}

impl fmt::Display for Recording {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "{}: {} frames of {} x {} at {} fps ({:.1} s of video), rendered ({}) in {:.1} s, encoded in {:.1} s, {:.1} s in all",
            self.path.display(),
            self.frames,
            self.width,
            self.height,
            self.fps,
            self.frames as f64 / self.fps,
            self.backend,
            self.render_seconds,
            self.encode_seconds,
            self.total_seconds
        )?;
        for p in &self.panels {
            let returns: Vec<String> = p
                .returns
                .iter()
                .zip(&p.steps)
                .zip(&p.terminated)
                .map(|((r, s), t)| {
                    format!(
                        "{r:.1} in {s} steps{}",
                        if *t { " (terminated)" } else { "" }
                    )
                })
                .collect();
            writeln!(
                f,
                "  {} on {}: {}",
                p.title.as_deref().unwrap_or("policy"),
                p.task,
                returns.join(", ")
            )?;
        }
        Ok(())
    }
}

/// The largest side of a whole frame (a grid of panels): GIF's 16-bit sides, with room.
const MAX_FRAME_SIDE: u32 = 8192;

/// Runs `options.episodes` episodes of every panel from the same seeds and writes them to `out`
/// (`.gif` or `.mp4`) as a grid, atomically. Everything that can be checked is checked before the
/// first frame: the format and ffmpeg, the folder, the sizes, the frame rate, the tasks and the
/// camera.
pub fn record(
    panels: Vec<Panel<'_>>,
    options: &Options,
    out: &Path,
) -> Result<Recording, VideoError> {
    let started = Instant::now();
    let format = preflight(out, options)?;
    if panels.is_empty() {
        return Err(VideoError::Other(
            "nothing to record: no run or model given".into(),
        ));
    }
    let columns = (panels.len() as f64).sqrt().ceil() as u32;
    let rows = (panels.len() as u32).div_ceil(columns);
    let (width, height) = (columns * options.width, rows * options.height);
    if width > MAX_FRAME_SIDE || height > MAX_FRAME_SIDE {
        return Err(VideoError::Size { width, height });
    }
    let mut states = Vec::with_capacity(panels.len());
    for panel in panels {
        let task = bex_tasks::make(&panel.task)?;
        let renderer = Renderer::new(
            &task,
            options.width,
            options.height,
            &options.camera,
            options.quality,
        )?;
        states.push(State {
            panel,
            task,
            renderer,
            frozen: None,
            result: None,
        });
    }
    let dt = states[0].task.info().dt;
    let fps = frame_rate(format, options.fps, dt)?;
    let backend = gl::current()?.backend().name();
    let mut results: Vec<PanelResult> = states
        .iter()
        .map(|s| PanelResult {
            title: s.panel.title.clone(),
            task: s.panel.task.clone(),
            returns: Vec::new(),
            steps: Vec::new(),
            terminated: Vec::new(),
        })
        .collect();
    let mut clock = Clock::default();
    let mut failure = None;
    let written = bex_core::export::replace_atomic(out, |tmp| {
        let mut run = || -> Result<(), VideoError> {
            let mut sink = encode::Encoder::open(format, tmp, width, height, fps)?;
            let mut grid = Grid::new(columns, options.width, options.height, width, height);
            for k in 0..options.episodes {
                let seed = options.seed.wrapping_add(k);
                episode(
                    &mut states,
                    options,
                    k,
                    seed,
                    fps,
                    &mut grid,
                    &mut sink,
                    &mut clock,
                    &mut results,
                )?;
            }
            clock.encode = sink.finish()?;
            Ok(())
        };
        run().map_err(|e| {
            let message = e.to_string();
            failure = Some(e);
            std::io::Error::other(message)
        })
    });
    if let Some(e) = failure {
        return Err(e);
    }
    written.map_err(|e| VideoError::Output {
        path: out.to_path_buf(),
        reason: e.to_string(),
    })?;
    Ok(Recording {
        path: out.to_path_buf(),
        format,
        frames: clock.frames,
        fps,
        width,
        height,
        backend,
        panels: results,
        render_seconds: clock.render,
        encode_seconds: clock.encode,
        total_seconds: started.elapsed().as_secs_f64(),
    })
}

/// What can be checked of a recording before anything runs (firmware-sim calls it before its
/// episodes): the format and ffmpeg, the output's folder, the panel size, the frame rate's range
/// and the episode count. [`record`] checks the rest (tasks, camera) when it makes the panels.
pub fn preflight(out: &Path, options: &Options) -> Result<Format, VideoError> {
    let format = Format::of(out)?;
    if format == Format::Mp4 {
        encode::check_ffmpeg()?;
    }
    encode::check_writable(out)?;
    render::check_size(options.width, options.height)?;
    if options.episodes == 0 {
        return Err(VideoError::Other("--episodes must be at least 1".into()));
    }
    // Any dt gives the same verdict on an asked rate; the default is always valid.
    frame_rate(format, options.fps, 0.01)?;
    Ok(format)
}

/// Whether `camera` names a camera of `task` (one message listing its cameras if not).
pub fn check_camera(task: &Task, camera: &CameraChoice) -> Result<(), VideoError> {
    camera::Camera::new(task.info().id, task.model(), camera)
        .map(drop)
        .map_err(VideoError::Camera)
}

/// The video's frame rate: `asked`, or the task's `render_fps` (at most 50 for a GIF).
fn frame_rate(format: Format, asked: Option<f64>, dt: f64) -> Result<f64, VideoError> {
    let render_fps = (1.0 / dt).round();
    let fps = match asked {
        Some(f) if !(f.is_finite() && f > 0.0 && f <= 1000.0) => {
            return Err(VideoError::Fps(format!(
                "--fps {f}: a frame rate must be a number above 0 and at most 1000"
            )));
        }
        Some(f) => f,
        None if format == Format::Gif => render_fps.min(encode::GIF_MAX_FPS),
        None => render_fps,
    };
    if format == Format::Gif && fps > encode::GIF_MAX_FPS {
        return Err(VideoError::Fps(format!(
            "--fps {fps}: a GIF plays at most {} frames a second (its delays are whole hundredths, \
             and players slow anything faster down); ask for less, or write an .mp4",
            encode::GIF_MAX_FPS
        )));
    }
    Ok(fps)
}

struct State<'a> {
    panel: Panel<'a>,
    task: Task,
    renderer: Renderer,
    /// A finished panel's last frame, held while the others go on.
    frozen: Option<Vec<u8>>,
    /// This episode's return, steps, and how it ended once it has.
    result: Option<(f64, usize, Option<bool>)>,
}

#[derive(Default)]
struct Clock {
    render: f64,
    encode: f64,
    frames: u64,
}

/// The whole frame: panels in rows of `columns`.
struct Grid {
    columns: u32,
    panel_width: u32,
    panel_height: u32,
    width: u32,
    rgb: Vec<u8>,
}

impl Grid {
    fn new(columns: u32, panel_width: u32, panel_height: u32, width: u32, height: u32) -> Self {
        Self {
            columns,
            panel_width,
            panel_height,
            width,
            // Cells without a panel stay dark grey.
            rgb: vec![40; 3 * width as usize * height as usize],
        }
    }

    fn put(&mut self, index: usize, panel: &[u8]) {
        let (col, row) = (index as u32 % self.columns, index as u32 / self.columns);
        let line = 3 * self.panel_width as usize;
        for y in 0..self.panel_height as usize {
            let top = (row * self.panel_height) as usize + y;
            let at = 3 * (top * self.width as usize + (col * self.panel_width) as usize);
            self.rgb[at..at + line].copy_from_slice(&panel[y * line..(y + 1) * line]);
        }
    }
}

/// One episode of every panel, in lockstep, framed at `fps`.
#[allow(clippy::too_many_arguments)]
fn episode(
    states: &mut [State<'_>],
    options: &Options,
    k: u64,
    seed: u64,
    fps: f64,
    grid: &mut Grid,
    sink: &mut encode::Encoder,
    clock: &mut Clock,
    results: &mut [PanelResult],
) -> Result<(), VideoError> {
    let mut observations = Vec::with_capacity(states.len());
    for s in states.iter_mut() {
        s.panel
            .actor
            .reset(seed)
            .map_err(|reason| VideoError::Policy {
                panel: label(s),
                step: 0,
                reason,
            })?;
        let obs = s.task.reset(Some(seed));
        observations.push(obs.iter().map(|&x| x as f32).collect::<Vec<f32>>());
        s.renderer.start(&s.task);
        s.frozen = None;
        s.result = Some((0.0, 0, None));
    }
    let dt = states[0].task.info().dt;
    let mut step = 0usize;
    let mut next_frame = 0.0f64;
    let mut last_framed = None;
    loop {
        let all_done = states
            .iter()
            .all(|s| s.result.is_some_and(|r| r.2.is_some()));
        // Frame every instant of video time the simulation has reached.
        while (step as f64) * dt >= next_frame - 1e-9 || (all_done && last_framed != Some(step)) {
            frame(states, options, k, grid, clock)?;
            sink.push(&grid.rgb)?;
            clock.frames += 1;
            last_framed = Some(step);
            next_frame += 1.0 / fps;
        }
        if all_done {
            break;
        }
        for (s, obs) in states.iter_mut().zip(observations.iter_mut()) {
            let Some((ret, steps, None)) = s.result else {
                continue;
            };
            let max = options.max_steps.unwrap_or(s.task.info().max_episode_steps);
            let action = s
                .panel
                .actor
                .act(obs)
                .map_err(|reason| VideoError::Policy {
                    panel: label(s),
                    step: steps,
                    reason,
                })?;
            let outcome = s.task.step(&action)?;
            let (ret, steps) = (ret + outcome.reward, steps + 1);
            let end = if outcome.terminated {
                Some(true)
            } else if outcome.truncated || steps >= max {
                Some(false)
            } else {
                None
            };
            s.result = Some((ret, steps, end));
            obs.clear();
            obs.extend(outcome.obs.iter().map(|&x| x as f32));
        }
        step += 1;
    }
    for (s, r) in states.iter().zip(results.iter_mut()) {
        let (ret, steps, end) = s.result.expect("every panel ran");
        r.returns.push(ret);
        r.steps.push(steps);
        r.terminated.push(end == Some(true));
    }
    Ok(())
}

fn label(s: &State<'_>) -> String {
    s.panel
        .title
        .clone()
        .unwrap_or_else(|| s.panel.task.clone())
}

/// Renders every panel (a finished one once more, then held) into the grid.
fn frame(
    states: &mut [State<'_>],
    options: &Options,
    k: u64,
    grid: &mut Grid,
    clock: &mut Clock,
) -> Result<(), VideoError> {
    for (index, s) in states.iter_mut().enumerate() {
        if let Some(rgb) = &s.frozen {
            grid.put(index, rgb);
            continue;
        }
        let (ret, steps, end) = s.result.expect("reset before framing");
        let mut overlay = Overlay {
            lines: Vec::new(),
            title: s.panel.title.clone(),
        };
        if options.overlay {
            overlay.lines.push(("step".into(), steps.to_string()));
            overlay.lines.push(("return".into(), format!("{ret:.1}")));
            overlay.lines.push(("mode".into(), s.panel.mode.clone()));
            if options.episodes > 1 {
                overlay.lines.push((
                    "episode".into(),
                    format!("{} of {}", k + 1, options.episodes),
                ));
            }
            match end {
                Some(true) => overlay.lines.push(("end".into(), "terminated".into())),
                Some(false) => overlay.lines.push(("end".into(), "time limit".into())),
                None => {}
            }
        } else {
            overlay.title = None;
        }
        let start = Instant::now();
        let rgb = s.renderer.render(&s.task, &overlay)?;
        clock.render += start.elapsed().as_secs_f64();
        grid.put(index, rgb);
        if end.is_some() {
            s.frozen = Some(rgb.to_vec());
        }
    }
    Ok(())
}
