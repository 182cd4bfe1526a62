//! One headless frame of a task after its reset, as a binary PPM: `cargo run -p bex-video
//! --example frame -- Hopper-v4 out.ppm [camera] [width] [height] [fast|full]`.
use bex_video::{CameraChoice, Overlay, Quality, Renderer};
use std::io::Write;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let id = args.get(1).map_or("Hopper-v4", String::as_str);
    let out = args.get(2).map_or("frame.ppm", String::as_str);
    let camera = CameraChoice::parse(args.get(3).map_or("default", String::as_str));
    let width = args.get(4).map_or(Ok(480), |s| s.parse())?;
    let height = args.get(5).map_or(Ok(480), |s| s.parse())?;
    let quality = match args.get(6).map(String::as_str) {
        Some("full") => Quality::Full,
        _ => Quality::Fast,
    };
    let mut task = bex_tasks::make(id)?;
    task.reset(Some(0));
    let mut renderer = Renderer::new(&task, width, height, &camera, quality)?;
    renderer.start(&task);
    let overlay = Overlay {
        lines: vec![("task".into(), id.into())],
        title: None,
    };
    let rgb = renderer.render(&task, &overlay)?;
    let mut file = std::fs::File::create(out)?;
    writeln!(file, "P6 {width} {height} 255")?;
    file.write_all(rgb)?;
    Ok(())
}
