//! `bex bench video`: how long one recorded episode takes to render and encode, headless.
//!
//! An open-loop gait (every actuator a sine, phases apart) drives the task for `--steps` steps,
//! so the episode runs its full length whatever the task (the default, HalfCheetah-v4, never
//! terminates, and at its render_fps of 20 every step is a frame). Each format is recorded once,
//! wall-clock time, into a temporary folder that is removed afterwards.
use anyhow::Result;
use bex_video::{Actor, CameraChoice, Options, Panel};

#[derive(clap::Args)]
pub struct VideoArgs {
    /// The task.
    #[arg(long, default_value = "HalfCheetah-v4")]
    task: String,
    /// Steps of the episode.
    #[arg(long, default_value_t = 1000)]
    steps: usize,
    /// Frame width in pixels.
    #[arg(long, default_value_t = 480)]
    width: u32,
    /// Frame height in pixels.
    #[arg(long, default_value_t = 480)]
    height: u32,
    /// Frames per second [default: the task's render_fps, at most 50 for the GIF].
    #[arg(long)]
    fps: Option<f64>,
    /// Formats to time (repeat the flag): gif, mp4.
    #[arg(long = "format", default_values_t = ["gif".to_string(), "mp4".to_string()])]
    formats: Vec<String>,
    /// `fast` (no shadows, no multisampling) or `full` (MuJoCo's defaults).
    #[arg(long, value_enum, default_value_t = super::record::QualityArg::Fast)]
    quality: super::record::QualityArg,
    /// The target: each recording must take less than this many seconds.
    #[arg(long, default_value_t = 30.0)]
    budget_s: f64,
}

/// Sines on every actuator: a gait that keeps a body moving through the whole episode.
struct Gait {
    low: Vec<f64>,
    high: Vec<f64>,
    dt: f64,
    t: usize,
}

impl Actor for Gait {
    fn reset(&mut self, _seed: u64) -> std::result::Result<(), String> {
        self.t = 0;
        Ok(())
    }

    fn act(&mut self, _obs: &[f32]) -> std::result::Result<Vec<f32>, String> {
        let time = self.t as f64 * self.dt;
        self.t += 1;
        Ok(self
            .low
            .iter()
            .zip(&self.high)
            .enumerate()
            .map(|(i, (lo, hi))| {
                let s = (std::f64::consts::TAU * 1.5 * time + i as f64).sin();
                (lo + (hi - lo) * 0.5 * (1.0 + s)) as f32
            })
            .collect())
    }
}

pub fn run(args: VideoArgs) -> Result<()> {
    let info = crate::tasks::make(&args.task)?.info().clone();
    let dir = std::env::temp_dir().join(format!("bex-bench-video-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let result = (|| -> Result<()> {
        println!(
            "{:<18} {:<6} {:>6} {:>7} {:>5} {:>10} {:>10} {:>9} {:>8}  backend",
            "task", "format", "steps", "frames", "fps", "render s", "encode s", "total s", "MiB",
        );
        let mut over = Vec::new();
        for format in &args.formats {
            let out = dir.join(format!("bench.{format}"));
            let panel = Panel {
                task: args.task.clone(),
                title: Some("bench".into()),
                mode: "open-loop gait".into(),
                actor: Box::new(Gait {
                    low: info.action_low.clone(),
                    high: info.action_high.clone(),
                    dt: info.dt,
                    t: 0,
                }),
            };
            let options = Options {
                width: args.width,
                height: args.height,
                fps: args.fps,
                camera: CameraChoice::Default,
                max_steps: Some(args.steps),
                quality: args.quality.into(),
                ..Options::default()
            };
            let r = bex_video::record(vec![panel], &options, &out)?;
            let bytes = std::fs::metadata(&out)?.len();
            println!(
                "{:<18} {:<6} {:>6} {:>7} {:>5} {:>10.2} {:>10.2} {:>9.2} {:>8.2}  {}",
                args.task,
                format,
                r.panels[0].steps[0],
                r.frames,
                r.fps,
                r.render_seconds,
                r.encode_seconds,
                r.total_seconds,
                bytes as f64 / (1 << 20) as f64,
                r.backend
            );
            if r.total_seconds >= args.budget_s {
                over.push(format!("{format} took {:.1} s", r.total_seconds));
            }
        }
        anyhow::ensure!(
            over.is_empty(),
            "over the {} s budget: {}",
            args.budget_s,
            over.join(", ")
        );
        Ok(())
    })();
    let _ = std::fs::remove_dir_all(&dir);
    result
}
