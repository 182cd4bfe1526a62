//! The cameras a video can be taken with: Gymnasium's default camera of each task, the same
//! camera held still, and the cameras the task's model file names.
//!
//! Gymnasium 1.4.0 renders every one of these tasks with a free camera (`mjCAMERA_FREE`): its
//! offscreen viewer points it at the median of the geoms' positions at a distance of the model's
//! extent, then applies the task's `DEFAULT_CAMERA_CONFIG` (Hopper: distance 3, lookat
//! (0, 0, 1.15), elevation -20, `trackbodyid` 2). MuJoCo's free camera ignores `trackbodyid`, so
//! Gymnasium's own videos lose a hopper after a few hops. Our `default` keeps that framing and
//! follows, in x and y, the body the config names (Hopper, Walker2d), or the torso on the tasks
//! whose config names none but whose body runs away (HalfCheetah, Ant, Swimmer); the pendulums'
//! cameras stay still, as in Gymnasium. `free` is Gymnasium's camera exactly, never moving.
use mujoco_rs::prelude::{MjModel, MjtObjBase, MjvCamera};

/// `DEFAULT_CAMERA_CONFIG` of a Gymnasium task (`None` fields are not set by it).
#[derive(Clone, Copy, Debug, Default)]
struct GymConfig {
    distance: Option<f64>,
    lookat: Option<[f64; 3]>,
    elevation: Option<f64>,
    /// The body `default` follows.
    follow: Option<usize>,
}

fn gym_config(task: &str) -> GymConfig {
    let family = task.rsplit_once('-').map_or(task, |(f, _)| f);
    let walker = |distance| GymConfig {
        distance: Some(distance),
        lookat: Some([0.0, 0.0, 1.15]),
        elevation: Some(-20.0),
        follow: Some(2),
    };
    match family {
        "Hopper" => walker(3.0),
        "Walker2d" => walker(4.0),
        "HalfCheetah" | "Ant" => GymConfig {
            distance: Some(4.0),
            follow: Some(1),
            ..GymConfig::default()
        },
        "Swimmer" => GymConfig {
            follow: Some(1),
            ..GymConfig::default()
        },
        "InvertedPendulum" => GymConfig {
            distance: Some(2.04),
            ..GymConfig::default()
        },
        // Gymnasium's v5 passes no config (its `default_camera_config` defaults to None).
        "InvertedDoublePendulum" if task.ends_with("-v4") => GymConfig {
            distance: Some(4.1225),
            lookat: Some([0.0, 0.0, 0.12250000000000005]),
            ..GymConfig::default()
        },
        _ => GymConfig::default(),
    }
}

/// How a camera is chosen on the command line.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum CameraChoice {
    /// Gymnasium's default camera, following the body (see the module docs).
    Default,
    /// Gymnasium's default camera, still.
    Free,
    /// A camera of the model file, by name (fixed or tracking as the file says).
    Named(String),
}

impl CameraChoice {
    pub fn parse(name: &str) -> Self {
        match name {
            "default" => Self::Default,
            "free" => Self::Free,
            other => Self::Named(other.to_owned()),
        }
    }
}

/// The names `--camera` accepts for `model`.
pub fn names(model: &MjModel) -> Vec<String> {
    let mut names = vec!["default".to_owned(), "free".to_owned()];
    names.extend((0..model.ffi().ncam as usize).filter_map(|id| camera_name(model, id)));
    names
}

fn camera_name(model: &MjModel, id: usize) -> Option<String> {
    let ffi = model.ffi();
    // SAFETY: name_cam holds ncam offsets into the NUL-separated names buffer of nnames bytes.
    unsafe {
        let offset = *ffi.name_camadr.add(id) as usize;
        let name = std::ffi::CStr::from_ptr(ffi.names.add(offset));
        let name = name.to_string_lossy().into_owned();
        (!name.is_empty()).then_some(name)
    }
}

/// A camera as rendered: MuJoCo's camera, and what moves it each frame.
#[derive(Clone, Debug)]
pub struct Camera {
    pub(crate) mj: MjvCamera,
    follow: Option<Follow>,
    choice: CameraChoice,
    gym: GymConfig,
}

#[derive(Clone, Copy, Debug)]
struct Follow {
    body: usize,
    /// The body's x, y and the camera's lookat x, y when the episode started.
    start_body: [f64; 2],
    start_lookat: [f64; 2],
}

impl Camera {
    /// The camera `choice` names on `task`'s model; an unknown name lists the known ones.
    pub fn new(task: &str, model: &MjModel, choice: &CameraChoice) -> Result<Self, String> {
        let gym = gym_config(task);
        let mj = match choice {
            CameraChoice::Default | CameraChoice::Free => MjvCamera::default(),
            CameraChoice::Named(name) => {
                let id = model
                    .name_to_id(MjtObjBase::mjOBJ_CAMERA, name)
                    .ok_or_else(|| {
                        format!(
                            "{task} has no camera '{name}'; its cameras: {}",
                            names(model).join(", ")
                        )
                    })?;
                MjvCamera::new_fixed(id)
            }
        };
        Ok(Self {
            mj,
            follow: None,
            choice: choice.clone(),
            gym,
        })
    }

    /// Sets the camera up for an episode starting in `data`'s state, as Gymnasium's viewer does on
    /// its first frame: lookat the median geom position, distance the model's extent, then the
    /// task's config.
    pub(crate) fn start(&mut self, model: &MjModel, geom_xpos: &[[f64; 3]], xpos: &[[f64; 3]]) {
        if matches!(self.choice, CameraChoice::Named(_)) {
            return;
        }
        let mut camera = MjvCamera::default();
        for axis in 0..3 {
            camera.lookat[axis] = median(geom_xpos.iter().map(|p| p[axis]).collect());
        }
        camera.distance = model.ffi().stat.extent;
        if let Some(d) = self.gym.distance {
            camera.distance = d;
        }
        if let Some(l) = self.gym.lookat {
            camera.lookat = l;
        }
        if let Some(e) = self.gym.elevation {
            camera.elevation = e;
        }
        let start_lookat = [camera.lookat[0], camera.lookat[1]];
        self.mj = camera;
        self.follow = match (&self.choice, self.gym.follow) {
            (CameraChoice::Default, Some(body)) if body < xpos.len() => Some(Follow {
                body,
                start_body: [xpos[body][0], xpos[body][1]],
                start_lookat,
            }),
            _ => None,
        };
    }

    /// Moves a following camera with its body.
    pub(crate) fn update(&mut self, xpos: &[[f64; 3]]) {
        if let Some(f) = self.follow {
            let body = xpos[f.body];
            for (axis, lookat) in self.mj.lookat.iter_mut().take(2).enumerate() {
                *lookat = f.start_lookat[axis] + body[axis] - f.start_body[axis];
            }
        }
    }
}

/// numpy's median: the middle value, or the mean of the two middle ones.
fn median(mut values: Vec<f64>) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    values.sort_by(f64::total_cmp);
    let n = values.len();
    if n % 2 == 1 {
        values[n / 2]
    } else {
        (values[n / 2 - 1] + values[n / 2]) / 2.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median_is_numpys() {
        assert_eq!(median(vec![3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(vec![4.0, 1.0, 2.0, 3.0]), 2.5);
    }

    #[test]
    fn the_configs_are_gymnasiums() {
        assert_eq!(gym_config("Hopper-v4").distance, Some(3.0));
        assert_eq!(gym_config("Walker2d-v5").distance, Some(4.0));
        assert!(gym_config("InvertedDoublePendulum-v5").distance.is_none());
        assert_eq!(
            gym_config("InvertedDoublePendulum-v4").distance,
            Some(4.1225)
        );
        assert!(gym_config("InvertedPendulum-v4").follow.is_none());
    }
}
