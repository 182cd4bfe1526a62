//! One task's frames: MuJoCo's own renderer (`mjv_updateScene`, `mjr_render`, `mjr_overlay`,
//! `mjr_readPixels`) into its offscreen framebuffer, on this thread's headless GL context.
//!
//! The renderer keeps its own copy of the task's model and data: each frame copies the task's
//! `qpos` and `qvel` in and runs `mj_forward`, so rendering never touches the physics the policy
//! is driven by (a recorded episode is the same episode unrecorded).
use crate::VideoError;
use crate::camera::{Camera, CameraChoice};
use crate::gl::{self, GlContext};
use bex_tasks::Task;
use mujoco_rs::prelude::{
    MjData, MjModel, MjrContext, MjrRectangle, MjtFont, MjtFontScale, MjtGridPos, MjtRndFlag,
    MjvOption, MjvPerturb, MjvScene,
};
use std::rc::Rc;

/// The largest width or height of one panel, in pixels: what every OpenGL the renderer runs on
/// can allocate as an offscreen buffer, and far more than a video needs.
pub const MAX_SIDE: u32 = 4096;

/// How much of MuJoCo's renderer a frame gets. Mesa renders in software here, where shadows and
/// multisampling cost most of a frame's time.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Quality {
    /// MuJoCo's scene without shadows and without multisampling (reflections, skybox and
    /// lighting as they are): several times faster than `Full` in software.
    #[default]
    Fast,
    /// MuJoCo's defaults, as Gymnasium renders: shadows, reflections, 4x multisampling.
    Full,
}

/// Text drawn over a frame, in MuJoCo's overlay font.
#[derive(Clone, Debug, Default)]
pub struct Overlay {
    /// Top left: labels and values, one per line.
    pub lines: Vec<(String, String)>,
    /// Top right: the panel's title (a run name).
    pub title: Option<String>,
}

/// Renders one task's state to RGB frames.
pub struct Renderer {
    // Field order is drop order: MuJoCo's context frees GL objects, so it goes before the GL
    // context (which the Rc may own alone).
    context: MjrContext,
    scene: MjvScene,
    data: MjData<Box<MjModel>>,
    option: MjvOption,
    camera: Camera,
    width: u32,
    height: u32,
    rgb: Vec<u8>,
    gl: Rc<GlContext>,
}

impl Renderer {
    /// A renderer of `task` at `width` x `height` pixels through `camera`, at `quality`.
    pub fn new(
        task: &Task,
        width: u32,
        height: u32,
        camera: &CameraChoice,
        quality: Quality,
    ) -> Result<Self, VideoError> {
        check_size(width, height)?;
        let id = task.info().id;
        let mut model = task.model().clone();
        let camera = Camera::new(id, &model, camera).map_err(VideoError::Camera)?;
        // SAFETY: offwidth/offheight only size the offscreen buffer mjr_makeContext allocates.
        unsafe {
            let global = &mut model.ffi_mut().vis.global;
            global.offwidth = global.offwidth.max(width as i32);
            global.offheight = global.offheight.max(height as i32);
            if quality == Quality::Fast {
                model.ffi_mut().vis.quality.offsamples = 0;
            }
        }
        let gl = gl::current()?;
        let mut scene = MjvScene::new(&model, model.ffi().ngeom as usize + 100);
        if quality == Quality::Fast {
            // SAFETY: a render flag is a byte MuJoCo reads as on or off.
            unsafe { scene.ffi_mut().flags[MjtRndFlag::mjRND_SHADOW as usize] = 0 };
        }
        // SAFETY: `gl` is current on this thread and outlives the context (field order).
        let mut context = unsafe { MjrContext::new(&model) };
        context.change_font(font_scale(height));
        context.offscreen();
        let data = MjData::new(Box::new(model));
        Ok(Self {
            context,
            scene,
            data,
            option: MjvOption::default(),
            camera,
            width,
            height,
            rgb: vec![0; 3 * width as usize * height as usize],
            gl,
        })
    }

    pub fn width(&self) -> u32 {
        self.width
    }

    pub fn height(&self) -> u32 {
        self.height
    }

    /// Starts an episode: the camera is set up for `task`'s current (reset) state.
    pub fn start(&mut self, task: &Task) {
        self.sync(task);
        let geoms = self.data.geom_xpos().to_vec();
        let bodies = self.data.xpos().to_vec();
        self.camera.start(self.data.model(), &geoms, &bodies);
    }

    fn sync(&mut self, task: &Task) {
        self.data.qpos_mut().copy_from_slice(task.qpos());
        self.data.qvel_mut().copy_from_slice(task.qvel());
        self.data.forward();
    }

    /// The frame of `task`'s current state with `overlay`, `height` rows of `width` RGB pixels,
    /// top row first.
    pub fn render(&mut self, task: &Task, overlay: &Overlay) -> Result<&[u8], VideoError> {
        self.sync(task);
        self.camera.update(self.data.xpos());
        self.gl.make_current()?;
        self.scene.update(
            &mut self.data,
            &self.option,
            &MjvPerturb::default(),
            &mut self.camera.mj,
        );
        self.context.offscreen();
        let viewport = MjrRectangle::new(0, 0, self.width as i32, self.height as i32);
        self.scene.render(&viewport, &self.context);
        let ascii = |s: &str| {
            s.chars()
                .map(|c| {
                    if c.is_ascii_graphic() || c == ' ' {
                        c
                    } else {
                        '?'
                    }
                })
                .collect::<String>()
        };
        if !overlay.lines.is_empty() {
            let left: Vec<String> = overlay.lines.iter().map(|(k, _)| ascii(k)).collect();
            let right: Vec<String> = overlay.lines.iter().map(|(_, v)| ascii(v)).collect();
            self.context.overlay(
                MjtFont::mjFONT_NORMAL,
                MjtGridPos::mjGRID_TOPLEFT,
                viewport,
                &left.join("\n"),
                Some(&right.join("\n")),
            );
        }
        if let Some(title) = &overlay.title {
            self.context.overlay(
                MjtFont::mjFONT_NORMAL,
                MjtGridPos::mjGRID_TOPRIGHT,
                viewport,
                &ascii(title),
                None,
            );
        }
        self.context
            .read_pixels(Some(&mut self.rgb), None, &viewport)
            .map_err(|e| VideoError::Gl(format!("reading the frame back: {e}")))?;
        flip_rows(&mut self.rgb, 3 * self.width as usize);
        Ok(&self.rgb)
    }
}

/// A size of 0 or past [`MAX_SIDE`] is one message, before any GL call.
pub fn check_size(width: u32, height: u32) -> Result<(), VideoError> {
    if width == 0 || height == 0 || width > MAX_SIDE || height > MAX_SIDE {
        return Err(VideoError::Size { width, height });
    }
    Ok(())
}

/// Big enough to read on a large frame, small enough to leave a small one visible.
fn font_scale(height: u32) -> MjtFontScale {
    match height {
        0..300 => MjtFontScale::mjFONTSCALE_100,
        300..900 => MjtFontScale::mjFONTSCALE_150,
        _ => MjtFontScale::mjFONTSCALE_200,
    }
}

/// OpenGL reads bottom row first.
fn flip_rows(pixels: &mut [u8], row: usize) {
    let rows = pixels.len() / row;
    for y in 0..rows / 2 {
        let (top, bottom) = pixels.split_at_mut((rows - 1 - y) * row);
        top[y * row..(y + 1) * row].swap_with_slice(&mut bottom[..row]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_flip() {
        let mut p = vec![1, 1, 2, 2, 3, 3];
        flip_rows(&mut p, 2);
        assert_eq!(p, [3, 3, 2, 2, 1, 1]);
    }
}
