//! Frames to a file: an animated GIF (the `gif` crate, one palette for the whole video) or an
//! MP4 (H.264 by Debian's `ffmpeg`, fed raw RGB on its stdin).
//!
//! Every output is written to a temporary file beside the target and renamed onto it only when
//! complete (`bex_core::export::replace_atomic`), so a failed or interrupted recording leaves no
//! partial video behind.
use crate::VideoError;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};

/// GIF frame delays are whole centiseconds and players slow anything under 2 down: 50 a second
/// is the fastest a GIF plays as written.
pub const GIF_MAX_FPS: f64 = 50.0;

/// The container, from the output's extension.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    Gif,
    Mp4,
}

impl Format {
    pub fn of(path: &Path) -> Result<Self, VideoError> {
        match path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase)
            .as_deref()
        {
            Some("gif") => Ok(Self::Gif),
            Some("mp4") => Ok(Self::Mp4),
            _ => Err(VideoError::Output {
                path: path.to_path_buf(),
                reason: "the video's name must end in .gif or .mp4".into(),
            }),
        }
    }
}

/// The ffmpeg to run: `$BEX_FFMPEG`, else `ffmpeg` on the PATH.
pub fn ffmpeg_program() -> PathBuf {
    std::env::var_os("BEX_FFMPEG")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("ffmpeg"))
}

/// Whether MP4 output can work here: one message when ffmpeg is missing.
pub fn check_ffmpeg() -> Result<(), VideoError> {
    let program = ffmpeg_program();
    match Command::new(&program)
        .arg("-version")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
    {
        Ok(status) if status.success() => Ok(()),
        _ => Err(VideoError::NoFfmpeg { program }),
    }
}

/// Checks, before any frame is rendered, that `path`'s folder exists and takes a new file.
pub fn check_writable(path: &Path) -> Result<(), VideoError> {
    let fail = |reason: String| VideoError::Output {
        path: path.to_path_buf(),
        reason,
    };
    if path.is_dir() {
        return Err(fail("is a folder".into()));
    }
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    if !dir.is_dir() {
        return Err(fail(format!("the folder {} does not exist", dir.display())));
    }
    let probe = dir.join(format!(".bex-video-probe-{}", std::process::id()));
    match std::fs::File::create(&probe) {
        Ok(_) => {
            let _ = std::fs::remove_file(&probe);
            Ok(())
        }
        Err(e) => Err(fail(format!("cannot write in {}: {e}", dir.display()))),
    }
}

/// A [`Sink`] on its own thread: frames are encoded while the next ones render (a bounded queue,
/// so a slow encoder holds the renderer back rather than piling frames up).
pub struct Encoder {
    frames: Option<std::sync::mpsc::SyncSender<Vec<u8>>>,
    spare: std::sync::mpsc::Receiver<Vec<u8>>,
    thread: Option<std::thread::JoinHandle<Result<f64, VideoError>>>,
}

impl Encoder {
    pub fn open(
        format: Format,
        tmp: &Path,
        width: u32,
        height: u32,
        fps: f64,
    ) -> Result<Self, VideoError> {
        let mut sink = Sink::open(format, tmp, width, height, fps)?;
        let (send, receive) = std::sync::mpsc::sync_channel::<Vec<u8>>(4);
        let (give_back, spare) = std::sync::mpsc::channel::<Vec<u8>>();
        let thread = std::thread::spawn(move || {
            let mut seconds = 0.0;
            for frame in receive {
                let start = std::time::Instant::now();
                sink.push(&frame)?;
                seconds += start.elapsed().as_secs_f64();
                let _ = give_back.send(frame);
            }
            let start = std::time::Instant::now();
            sink.finish()?;
            Ok(seconds + start.elapsed().as_secs_f64())
        });
        Ok(Self {
            frames: Some(send),
            spare,
            thread: Some(thread),
        })
    }

    /// Queues a copy of `rgb`; a failed encoder's error comes back here or from [`Self::finish`].
    pub fn push(&mut self, rgb: &[u8]) -> Result<(), VideoError> {
        let mut frame = self.spare.try_recv().unwrap_or_default();
        frame.clear();
        frame.extend_from_slice(rgb);
        let sent = self.frames.as_ref().map(|f| f.send(frame));
        match sent {
            Some(Ok(())) => Ok(()),
            // The thread stopped: its error says why.
            _ => Err(self
                .join()
                .err()
                .unwrap_or_else(|| VideoError::Encode("the encoder stopped".into()))),
        }
    }

    fn join(&mut self) -> Result<f64, VideoError> {
        drop(self.frames.take());
        match self.thread.take().map(std::thread::JoinHandle::join) {
            Some(Ok(result)) => result,
            Some(Err(_)) => Err(VideoError::Encode("the encoder thread panicked".into())),
            None => Err(VideoError::Encode("the encoder already stopped".into())),
        }
    }

    /// Finishes the file; the seconds the encoder spent.
    pub fn finish(mut self) -> Result<f64, VideoError> {
        self.join()
    }
}

impl Drop for Encoder {
    fn drop(&mut self) {
        // An abandoned recording: let the thread end (its sink removes nothing; the caller's
        // temporary file is removed by replace_atomic).
        drop(self.frames.take());
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

/// Where frames go.
pub enum Sink {
    Gif(Box<GifSink>),
    Mp4(Mp4Sink),
}

impl Sink {
    /// Opens the encoder writing to `tmp` (the temporary file the caller renames).
    pub fn open(
        format: Format,
        tmp: &Path,
        width: u32,
        height: u32,
        fps: f64,
    ) -> Result<Self, VideoError> {
        Ok(match format {
            Format::Gif => Self::Gif(Box::new(GifSink::open(tmp, width, height, fps)?)),
            Format::Mp4 => Self::Mp4(Mp4Sink::open(tmp, width, height, fps)?),
        })
    }

    /// One frame, `height` rows of `width` RGB pixels.
    pub fn push(&mut self, rgb: &[u8]) -> Result<(), VideoError> {
        match self {
            Self::Gif(g) => g.push(rgb),
            Self::Mp4(m) => m.push(rgb),
        }
    }

    /// Finishes the file.
    pub fn finish(self) -> Result<(), VideoError> {
        match self {
            Self::Gif(g) => (*g).finish(),
            Self::Mp4(m) => m.finish(),
        }
    }
}

/// A GIF with one global palette, learnt (NeuQuant) from the first frame: the scenes' colours
/// hardly change, and one palette keeps the colours steady and the encoding fast. Each frame's
/// pixels are mapped through a 32768-entry table (5 bits a channel) filled as colours appear.
pub struct GifSink {
    encoder: Option<gif::Encoder<BufWriter<std::fs::File>>>,
    file: Option<BufWriter<std::fs::File>>,
    width: u16,
    height: u16,
    fps: f64,
    frames: u64,
    quant: Option<color_quant::NeuQuant>,
    table: Vec<u16>,
    indices: Vec<u8>,
    /// The previous frame's indices: a frame stores only the rectangle that changed.
    previous: Vec<u8>,
}

const UNMAPPED: u16 = u16::MAX;

impl GifSink {
    fn open(tmp: &Path, width: u32, height: u32, fps: f64) -> Result<Self, VideoError> {
        let file = std::fs::File::create(tmp).map_err(|e| VideoError::Output {
            path: tmp.to_path_buf(),
            reason: e.to_string(),
        })?;
        let too_big = || VideoError::Size { width, height };
        Ok(Self {
            encoder: None,
            file: Some(BufWriter::new(file)),
            width: u16::try_from(width).map_err(|_| too_big())?,
            height: u16::try_from(height).map_err(|_| too_big())?,
            fps,
            frames: 0,
            quant: None,
            table: vec![UNMAPPED; 1 << 15],
            indices: vec![0; width as usize * height as usize],
            previous: Vec::new(),
        })
    }

    fn push(&mut self, rgb: &[u8]) -> Result<(), VideoError> {
        if self.quant.is_none() {
            let rgba: Vec<u8> = rgb
                .chunks_exact(3)
                .flat_map(|p| [p[0], p[1], p[2], 255])
                .collect();
            let quant = color_quant::NeuQuant::new(10, 256, &rgba);
            let file = self.file.take().expect("the file is taken once");
            let mut encoder =
                gif::Encoder::new(file, self.width, self.height, &quant.color_map_rgb())
                    .map_err(gif_error)?;
            encoder
                .set_repeat(gif::Repeat::Infinite)
                .map_err(gif_error)?;
            self.encoder = Some(encoder);
            self.quant = Some(quant);
        }
        let quant = self.quant.as_ref().expect("made above");
        for (pixel, index) in rgb.chunks_exact(3).zip(self.indices.iter_mut()) {
            let key = (usize::from(pixel[0] >> 3) << 10)
                | (usize::from(pixel[1] >> 3) << 5)
                | usize::from(pixel[2] >> 3);
            let mut mapped = self.table[key];
            if mapped == UNMAPPED {
                let centre = |v: u8| (v & 0xF8) | 4;
                mapped =
                    quant.index_of(&[centre(pixel[0]), centre(pixel[1]), centre(pixel[2]), 255])
                        as u16;
                self.table[key] = mapped;
            }
            *index = mapped as u8;
        }
        // Delays in whole centiseconds that add up to the right clock: frame k ends at k+1 / fps.
        let at = |k: u64| (k as f64 * 100.0 / self.fps).round() as u64;
        let delay = (at(self.frames + 1) - at(self.frames)).max(2);
        // Only the rectangle that changed (at least one pixel), drawn over the previous frame.
        let (w, h) = (usize::from(self.width), usize::from(self.height));
        let (left, top, right, bottom) = if self.previous.is_empty() {
            (0, 0, w, h)
        } else {
            changed(&self.previous, &self.indices, w, h).unwrap_or((0, 0, 1, 1))
        };
        let pixels: Vec<u8> = (top..bottom)
            .flat_map(|y| self.indices[y * w + left..y * w + right].iter().copied())
            .collect();
        let mut frame = gif::Frame::from_indexed_pixels(
            (right - left) as u16,
            (bottom - top) as u16,
            pixels,
            None,
        );
        frame.left = left as u16;
        frame.top = top as u16;
        frame.dispose = gif::DisposalMethod::Keep;
        frame.delay = u16::try_from(delay).unwrap_or(u16::MAX);
        std::mem::swap(&mut self.previous, &mut self.indices);
        if self.indices.is_empty() {
            self.indices = vec![0; w * h];
        }
        self.encoder
            .as_mut()
            .expect("made with the palette")
            .write_frame(&frame)
            .map_err(gif_error)?;
        self.frames += 1;
        Ok(())
    }

    fn finish(self) -> Result<(), VideoError> {
        let Some(encoder) = self.encoder else {
            return Err(VideoError::Encode("no frame was rendered".into()));
        };
        let mut file = encoder.into_inner().map_err(gif_error)?;
        file.flush().map_err(|e| VideoError::Encode(e.to_string()))
    }
}

/// The bounding box `(left, top, right, bottom)` (exclusive) of the pixels that differ between
/// two `w x h` index images, `None` when none do.
fn changed(a: &[u8], b: &[u8], w: usize, h: usize) -> Option<(usize, usize, usize, usize)> {
    let row_differs = |y: usize| a[y * w..(y + 1) * w] != b[y * w..(y + 1) * w];
    let top = (0..h).find(|&y| row_differs(y))?;
    let bottom = (top..h)
        .rev()
        .find(|&y| row_differs(y))
        .map_or(top + 1, |y| y + 1);
    let column_differs = |x: usize| (top..bottom).any(|y| a[y * w + x] != b[y * w + x]);
    let left = (0..w).find(|&x| column_differs(x)).unwrap_or(0);
    let right = (left..w)
        .rev()
        .find(|&x| column_differs(x))
        .map_or(left + 1, |x| x + 1);
    Some((left, top, right, bottom))
}

fn gif_error(e: gif::EncodingError) -> VideoError {
    VideoError::Encode(format!("GIF: {e}"))
}

/// H.264 in MP4 by ffmpeg, raw RGB frames through a pipe.
pub struct Mp4Sink {
    child: Option<Child>,
    stdin: Option<BufWriter<ChildStdin>>,
}

impl Mp4Sink {
    fn open(tmp: &Path, width: u32, height: u32, fps: f64) -> Result<Self, VideoError> {
        let program = ffmpeg_program();
        let mut child = Command::new(&program)
            .args([
                "-hide_banner",
                "-loglevel",
                "error",
                "-y",
                "-f",
                "rawvideo",
                "-pix_fmt",
                "rgb24",
            ])
            .args([
                "-s",
                &format!("{width}x{height}"),
                "-framerate",
                &format!("{fps}"),
                "-i",
                "-",
            ])
            // yuv420p (what every player plays) needs even sides: pad an odd one by a pixel.
            .args([
                "-vf",
                "pad=ceil(iw/2)*2:ceil(ih/2)*2",
                "-c:v",
                "libx264",
                "-preset",
                "ultrafast",
            ])
            .args([
                "-crf",
                "23",
                "-pix_fmt",
                "yuv420p",
                "-movflags",
                "+faststart",
                "-f",
                "mp4",
            ])
            .arg(tmp)
            .stdin(Stdio::piped())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|_| VideoError::NoFfmpeg { program })?;
        let stdin = child.stdin.take().map(BufWriter::new);
        Ok(Self {
            child: Some(child),
            stdin,
        })
    }

    fn push(&mut self, rgb: &[u8]) -> Result<(), VideoError> {
        let stdin = self.stdin.as_mut().expect("open until finish");
        if stdin.write_all(rgb).is_err() {
            return Err(self
                .wait()
                .err()
                .unwrap_or_else(|| VideoError::Encode("ffmpeg stopped taking frames".into())));
        }
        Ok(())
    }

    /// Closes ffmpeg's input and waits for it; its own words when it failed.
    fn wait(&mut self) -> Result<(), VideoError> {
        if let Some(mut stdin) = self.stdin.take() {
            let _ = stdin.flush();
        }
        let Some(child) = self.child.take() else {
            return Ok(());
        };
        let output = child
            .wait_with_output()
            .map_err(|e| VideoError::Encode(format!("ffmpeg: {e}")))?;
        if output.status.success() {
            Ok(())
        } else {
            Err(VideoError::Encode(format!(
                "ffmpeg failed: {}",
                String::from_utf8_lossy(&output.stderr).trim()
            )))
        }
    }

    fn finish(mut self) -> Result<(), VideoError> {
        self.wait()
    }
}

impl Drop for Mp4Sink {
    fn drop(&mut self) {
        // An abandoned recording: stop ffmpeg rather than leave it waiting on its input.
        drop(self.stdin.take());
        if let Some(mut child) = self.child.take() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::changed;

    #[test]
    fn the_changed_rectangle_bounds_every_difference() {
        let a = vec![0u8; 5 * 4];
        let mut b = a.clone();
        assert_eq!(changed(&a, &b, 5, 4), None);
        b[5 + 3] = 1; // x 3, y 1
        b[2 * 5 + 1] = 1; // x 1, y 2
        assert_eq!(changed(&a, &b, 5, 4), Some((1, 1, 4, 3)));
    }
}
