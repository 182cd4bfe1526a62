//! An offscreen OpenGL context that needs no display: EGL (Mesa's device or surfaceless
//! platform) or OSMesa, chosen the way MuJoCo and Gymnasium do, by `MUJOCO_GL`.
//!
//! Both libraries are opened at run time (`dlopen`), so building bex needs neither; a machine
//! without them gets one message naming the Debian packages. MuJoCo then finds the GL functions
//! itself (its loader asks the platform library already loaded in the process).
//!
//! One context per thread, shared by every renderer on it ([`current`]): MuJoCo's rendering
//! contexts each keep their own framebuffers, so several panels render through one GL context.
use crate::VideoError;
use std::ffi::{CStr, CString, c_void};
use std::rc::{Rc, Weak};

/// Which platform library made the context.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Backend {
    Egl,
    OsMesa,
}

impl Backend {
    pub fn name(self) -> &'static str {
        match self {
            Self::Egl => "egl",
            Self::OsMesa => "osmesa",
        }
    }
}

/// What the packages are called when a library is missing.
const PACKAGES: &str =
    "libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6 (Debian; scripts/setup.sh installs them)";

/// A made-current offscreen context. Dropping it destroys the context.
pub struct GlContext {
    backend: Backend,
    inner: Inner,
}

enum Inner {
    Egl {
        lib: Library,
        display: *mut c_void,
        context: *mut c_void,
        surface: *mut c_void,
    },
    OsMesa {
        lib: Library,
        context: *mut c_void,
        /// OSMesa draws its default framebuffer here; MuJoCo renders to its own offscreen one.
        _buffer: Vec<u8>,
    },
}

thread_local! {
    static CURRENT: std::cell::RefCell<Weak<GlContext>> = const { std::cell::RefCell::new(Weak::new()) };
}

/// This thread's context, made the first time a renderer asks for it and kept while any
/// renderer holds it.
pub fn current() -> Result<Rc<GlContext>, VideoError> {
    CURRENT.with(|cell| {
        if let Some(gl) = cell.borrow().upgrade() {
            gl.make_current()?;
            return Ok(gl);
        }
        let gl = Rc::new(GlContext::new()?);
        *cell.borrow_mut() = Rc::downgrade(&gl);
        Ok(gl)
    })
}

impl GlContext {
    /// The backend `MUJOCO_GL` names (`egl` or `osmesa`); unset, EGL and then OSMesa.
    pub fn new() -> Result<Self, VideoError> {
        let wanted = std::env::var("MUJOCO_GL").ok();
        match wanted.as_deref() {
            Some("egl") => Self::egl(),
            Some("osmesa") => Self::osmesa(),
            None | Some("") => Self::egl().or_else(|egl| {
                Self::osmesa()
                    .map_err(|osmesa| VideoError::Gl(format!("{egl}; OSMesa neither: {osmesa}")))
            }),
            Some(other) => Err(VideoError::Gl(format!(
                "MUJOCO_GL={other}: bex renders headless only, with MUJOCO_GL=egl or MUJOCO_GL=osmesa \
                 (unset: EGL, then OSMesa)"
            ))),
        }
    }

    pub fn backend(&self) -> Backend {
        self.backend
    }

    /// Makes the context current on this thread again (after another library changed it).
    pub fn make_current(&self) -> Result<(), VideoError> {
        // SAFETY: every pointer was returned by the library that made the context and lives until
        // drop; the function signatures are the platform's.
        let ok = unsafe {
            match &self.inner {
                Inner::Egl {
                    lib,
                    display,
                    context,
                    surface,
                } => {
                    let make: EglMakeCurrent = lib.sym("eglMakeCurrent")?;
                    make(*display, *surface, *surface, *context) != 0
                }
                Inner::OsMesa {
                    lib,
                    context,
                    _buffer,
                } => {
                    let make: OsMesaMakeCurrent = lib.sym("OSMesaMakeCurrent")?;
                    make(
                        *context,
                        _buffer.as_ptr() as *mut c_void,
                        GL_UNSIGNED_BYTE,
                        OSMESA_SIZE,
                        OSMESA_SIZE,
                    ) != 0
                }
            }
        };
        if ok {
            Ok(())
        } else {
            Err(VideoError::Gl(format!(
                "could not make the {} context current",
                self.backend.name()
            )))
        }
    }

    fn egl() -> Result<Self, VideoError> {
        let lib = Library::open(&["libEGL.so.1", "libEGL.so"]).map_err(|e| {
            VideoError::Gl(format!("EGL is not installed ({e}); install {PACKAGES}"))
        })?;
        // SAFETY: the EGL 1.5 / EXT signatures below are the Khronos ones; every handle passed is
        // one EGL returned, and failures are checked before use.
        unsafe {
            let get_proc: EglGetProcAddress = lib.sym("eglGetProcAddress")?;
            let initialize: EglInitialize = lib.sym("eglInitialize")?;
            let bind_api: EglBindApi = lib.sym("eglBindAPI")?;
            let choose: EglChooseConfig = lib.sym("eglChooseConfig")?;
            let create_context: EglCreateContext = lib.sym("eglCreateContext")?;
            let create_pbuffer: EglCreatePbufferSurface = lib.sym("eglCreatePbufferSurface")?;
            let make_current: EglMakeCurrent = lib.sym("eglMakeCurrent")?;
            let get_error: EglGetError = lib.sym("eglGetError")?;
            let proc = |name: &str| {
                let name = CString::new(name).expect("no NUL in a name");
                get_proc(name.as_ptr())
            };
            let platform_display = proc("eglGetPlatformDisplayEXT");
            if platform_display.is_null() {
                return Err(VideoError::Gl(
                    "this EGL has no eglGetPlatformDisplayEXT, so it cannot render without a display"
                        .into(),
                ));
            }
            let platform_display: EglGetPlatformDisplayExt = std::mem::transmute(platform_display);
            // Mesa's devices first (the software one always exists), then its surfaceless platform.
            let mut displays = Vec::new();
            let query = proc("eglQueryDevicesEXT");
            if !query.is_null() {
                let query: EglQueryDevicesExt = std::mem::transmute(query);
                let mut devices = [std::ptr::null_mut(); 16];
                let mut n = 0;
                if query(devices.len() as i32, devices.as_mut_ptr(), &mut n) != 0 {
                    for &device in &devices[..n.clamp(0, 16) as usize] {
                        displays.push((EGL_PLATFORM_DEVICE_EXT, device));
                    }
                }
            }
            displays.push((EGL_PLATFORM_SURFACELESS_MESA, std::ptr::null_mut()));
            let mut last = String::from("no EGL display");
            for (platform, native) in displays {
                let display = platform_display(platform, native, std::ptr::null());
                let (mut major, mut minor) = (0, 0);
                if display.is_null() || initialize(display, &mut major, &mut minor) == 0 {
                    last = format!("eglInitialize failed (EGL error {:#x})", get_error());
                    continue;
                }
                if bind_api(EGL_OPENGL_API) == 0 {
                    last = "this EGL display has no desktop OpenGL".into();
                    continue;
                }
                let attributes = [
                    EGL_RED_SIZE,
                    8,
                    EGL_GREEN_SIZE,
                    8,
                    EGL_BLUE_SIZE,
                    8,
                    EGL_DEPTH_SIZE,
                    24,
                    EGL_STENCIL_SIZE,
                    8,
                    EGL_RENDERABLE_TYPE,
                    EGL_OPENGL_BIT,
                    EGL_SURFACE_TYPE,
                    EGL_PBUFFER_BIT,
                    EGL_NONE,
                ];
                let mut config = std::ptr::null_mut();
                let mut count = 0;
                if choose(display, attributes.as_ptr(), &mut config, 1, &mut count) == 0
                    || count < 1
                {
                    last = "no EGL config with OpenGL, a depth and a stencil buffer".into();
                    continue;
                }
                let context =
                    create_context(display, config, std::ptr::null_mut(), std::ptr::null());
                if context.is_null() {
                    last = format!("eglCreateContext failed (EGL error {:#x})", get_error());
                    continue;
                }
                // MuJoCo renders into its own framebuffer object: a 1x1 pbuffer only makes the
                // context current on EGLs without surfaceless contexts.
                let mut surface = std::ptr::null_mut();
                if make_current(display, surface, surface, context) == 0 {
                    let size = [EGL_WIDTH, 1, EGL_HEIGHT, 1, EGL_NONE];
                    surface = create_pbuffer(display, config, size.as_ptr());
                    if surface.is_null() || make_current(display, surface, surface, context) == 0 {
                        last = format!("eglMakeCurrent failed (EGL error {:#x})", get_error());
                        continue;
                    }
                }
                return Ok(Self {
                    backend: Backend::Egl,
                    inner: Inner::Egl {
                        lib,
                        display,
                        context,
                        surface,
                    },
                });
            }
            Err(VideoError::Gl(format!(
                "EGL could not make a context: {last}"
            )))
        }
    }

    fn osmesa() -> Result<Self, VideoError> {
        let lib =
            Library::open(&["libOSMesa.so.8", "libOSMesa.so.6", "libOSMesa.so"]).map_err(|e| {
                VideoError::Gl(format!("OSMesa is not installed ({e}); install {PACKAGES}"))
            })?;
        // SAFETY: OSMesa's documented signatures; the buffer outlives the context (both are
        // owned by the value returned).
        unsafe {
            let create: OsMesaCreateContextExt = lib.sym("OSMesaCreateContextExt")?;
            let make: OsMesaMakeCurrent = lib.sym("OSMesaMakeCurrent")?;
            let context = create(OSMESA_RGBA, 24, 8, 0, std::ptr::null_mut());
            if context.is_null() {
                return Err(VideoError::Gl("OSMesaCreateContextExt failed".into()));
            }
            let buffer = vec![0u8; (OSMESA_SIZE * OSMESA_SIZE * 4) as usize];
            if make(
                context,
                buffer.as_ptr() as *mut c_void,
                GL_UNSIGNED_BYTE,
                OSMESA_SIZE,
                OSMESA_SIZE,
            ) == 0
            {
                return Err(VideoError::Gl("OSMesaMakeCurrent failed".into()));
            }
            Ok(Self {
                backend: Backend::OsMesa,
                inner: Inner::OsMesa {
                    lib,
                    context,
                    _buffer: buffer,
                },
            })
        }
    }
}

impl Drop for GlContext {
    fn drop(&mut self) {
        // SAFETY: the handles are the ones this value made; nothing uses them after drop.
        unsafe {
            match &self.inner {
                Inner::Egl {
                    lib,
                    display,
                    context,
                    surface,
                } => {
                    if let (Ok(make), Ok(destroy)) = (
                        lib.sym::<EglMakeCurrent>("eglMakeCurrent"),
                        lib.sym::<EglDestroyContext>("eglDestroyContext"),
                    ) {
                        let none = std::ptr::null_mut();
                        make(*display, none, none, none);
                        if !surface.is_null()
                            && let Ok(destroy_surface) =
                                lib.sym::<EglDestroySurface>("eglDestroySurface")
                        {
                            destroy_surface(*display, *surface);
                        }
                        destroy(*display, *context);
                    }
                }
                Inner::OsMesa { lib, context, .. } => {
                    if let Ok(destroy) = lib.sym::<OsMesaDestroyContext>("OSMesaDestroyContext") {
                        destroy(*context);
                    }
                }
            }
        }
    }
}

/// A library opened with `dlopen`, closed on drop.
struct Library(*mut c_void);

impl Library {
    fn open(names: &[&str]) -> Result<Self, String> {
        let mut last = String::new();
        for name in names {
            let c = CString::new(*name).expect("no NUL in a library name");
            // SAFETY: dlopen with a valid C string; the handle is checked.
            let handle = unsafe { libc::dlopen(c.as_ptr(), libc::RTLD_NOW | libc::RTLD_GLOBAL) };
            if !handle.is_null() {
                return Ok(Self(handle));
            }
            // SAFETY: dlerror returns a thread-local C string or null.
            let error = unsafe { libc::dlerror() };
            last = if error.is_null() {
                format!("{name} not found")
            } else {
                // SAFETY: non-null dlerror strings are NUL-terminated.
                unsafe { CStr::from_ptr(error) }
                    .to_string_lossy()
                    .into_owned()
            };
        }
        Err(last)
    }

    /// The symbol `name` as the function type `F`.
    ///
    /// # Safety
    /// `F` must be the symbol's real (extern "C" fn pointer) type.
    unsafe fn sym<F: Copy>(&self, name: &str) -> Result<F, VideoError> {
        let c = CString::new(name).expect("no NUL in a symbol name");
        // SAFETY: a valid handle and C string.
        let pointer = unsafe { libc::dlsym(self.0, c.as_ptr()) };
        if pointer.is_null() {
            return Err(VideoError::Gl(format!("the GL library has no {name}")));
        }
        assert_eq!(std::mem::size_of::<F>(), std::mem::size_of::<*mut c_void>());
        // SAFETY: the caller names the symbol's type; both are pointer-sized.
        Ok(unsafe { std::mem::transmute_copy(&pointer) })
    }
}

impl Drop for Library {
    fn drop(&mut self) {
        // Mesa's libraries do not support being unloaded and reloaded in one process: keep them.
        let _ = self.0;
    }
}

type EglGetProcAddress = unsafe extern "C" fn(*const libc::c_char) -> *mut c_void;
type EglGetPlatformDisplayExt = unsafe extern "C" fn(u32, *mut c_void, *const i32) -> *mut c_void;
type EglQueryDevicesExt = unsafe extern "C" fn(i32, *mut *mut c_void, *mut i32) -> u32;
type EglInitialize = unsafe extern "C" fn(*mut c_void, *mut i32, *mut i32) -> u32;
type EglBindApi = unsafe extern "C" fn(u32) -> u32;
type EglChooseConfig =
    unsafe extern "C" fn(*mut c_void, *const i32, *mut *mut c_void, i32, *mut i32) -> u32;
type EglCreateContext =
    unsafe extern "C" fn(*mut c_void, *mut c_void, *mut c_void, *const i32) -> *mut c_void;
type EglCreatePbufferSurface =
    unsafe extern "C" fn(*mut c_void, *mut c_void, *const i32) -> *mut c_void;
type EglMakeCurrent =
    unsafe extern "C" fn(*mut c_void, *mut c_void, *mut c_void, *mut c_void) -> u32;
type EglDestroyContext = unsafe extern "C" fn(*mut c_void, *mut c_void) -> u32;
type EglDestroySurface = unsafe extern "C" fn(*mut c_void, *mut c_void) -> u32;
type EglGetError = unsafe extern "C" fn() -> i32;
type OsMesaCreateContextExt = unsafe extern "C" fn(u32, i32, i32, i32, *mut c_void) -> *mut c_void;
type OsMesaMakeCurrent = unsafe extern "C" fn(*mut c_void, *mut c_void, u32, i32, i32) -> u8;
type OsMesaDestroyContext = unsafe extern "C" fn(*mut c_void);

const EGL_PLATFORM_DEVICE_EXT: u32 = 0x313F;
const EGL_PLATFORM_SURFACELESS_MESA: u32 = 0x31DD;
const EGL_OPENGL_API: u32 = 0x30A2;
const EGL_NONE: i32 = 0x3038;
const EGL_RED_SIZE: i32 = 0x3024;
const EGL_GREEN_SIZE: i32 = 0x3023;
const EGL_BLUE_SIZE: i32 = 0x3022;
const EGL_DEPTH_SIZE: i32 = 0x3025;
const EGL_STENCIL_SIZE: i32 = 0x3026;
const EGL_RENDERABLE_TYPE: i32 = 0x3040;
const EGL_OPENGL_BIT: i32 = 0x0008;
const EGL_SURFACE_TYPE: i32 = 0x3033;
const EGL_PBUFFER_BIT: i32 = 0x0001;
const EGL_WIDTH: i32 = 0x3057;
const EGL_HEIGHT: i32 = 0x3056;
const OSMESA_RGBA: u32 = 0x1908;
const GL_UNSIGNED_BYTE: u32 = 0x1401;
const OSMESA_SIZE: i32 = 16;
