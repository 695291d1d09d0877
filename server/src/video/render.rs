//! Pictures of a scene: MuJoCo's offscreen renderer on an EGL context (a GPU's, or Mesa's
//! software device where there is none), one fixed camera per view, the views side by side.
//!
//! An EGL context belongs to the thread that made it: a [`Renderer`] is made, used and
//! dropped on one thread (the recording thread of [`super::record`]).
use std::sync::Arc;

use mujoco_rs::prelude::*;
use mujoco_rs::renderer::MjRenderer;

use crate::error::{Error, Result};

/// One view's size in pixels. Multiples of 16 (H.264's macroblock) and within MuJoCo's
/// default offscreen buffer (640 x 480).
pub const VIEW_WIDTH: usize = 384;
pub const VIEW_HEIGHT: usize = 288;

/// The cameras a video can show: robosuite's table-arena cameras.
pub const CAMERAS: [&str; 4] = ["frontview", "sideview", "birdview", "agentview"];

/// The cameras `names` asks for (`field` names them in errors): default `frontview`; each
/// from [`CAMERAS`], once, at most 2 (`bounds::video::CAMERAS`).
pub fn cameras(field: &str, names: Vec<String>) -> Result<Vec<String>> {
    use crate::bounds::video::CAMERAS as MOST;
    if names.is_empty() {
        return Ok(vec![CAMERAS[0].to_owned()]);
    }
    if !MOST.contains(names.len()) {
        return Err(Error::invalid(
            field,
            format!("{} cameras; at most {}", names.len(), MOST.max),
        ));
    }
    for (i, name) in names.iter().enumerate() {
        if !CAMERAS.contains(&name.as_str()) {
            return Err(Error::invalid(
                format!("{field}[{i}]"),
                format!(
                    "unknown camera {}; known: {}",
                    crate::error::quote(name),
                    CAMERAS.join(", ")
                ),
            ));
        }
        if names[..i].contains(name) {
            return Err(Error::invalid(
                format!("{field}[{i}]"),
                format!("{} is named twice", crate::error::quote(name)),
            ));
        }
    }
    Ok(names)
}

/// An RGB picture, row-major, 3 bytes a pixel, top row first.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Image {
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<u8>,
}

impl Image {
    /// A picture of one colour.
    pub fn filled(width: usize, height: usize, colour: [u8; 3]) -> Self {
        Self { width, height, rgb: colour.repeat(width * height) }
    }

    /// Copies `other` in with its top-left corner at (`x`, `y`); what falls outside is cut.
    pub fn paste(&mut self, other: &Image, x: usize, y: usize) {
        let w = other.width.min(self.width.saturating_sub(x));
        for row in 0..other.height.min(self.height.saturating_sub(y)) {
            let to = ((y + row) * self.width + x) * 3;
            let from = row * other.width * 3;
            self.rgb[to..to + 3 * w].copy_from_slice(&other.rgb[from..from + 3 * w]);
        }
    }

    /// Fills the rectangle at (`x`, `y`) of `w` x `h` (cut at the edges).
    pub fn fill(&mut self, x: usize, y: usize, w: usize, h: usize, colour: [u8; 3]) {
        for row in y..(y + h).min(self.height) {
            for col in x..(x + w).min(self.width) {
                let i = (row * self.width + col) * 3;
                self.rgb[i..i + 3].copy_from_slice(&colour);
            }
        }
    }

    /// The mean absolute difference of two pictures of the same size, per byte.
    pub fn mean_abs_diff(&self, other: &Image) -> f64 {
        let n = self.rgb.len().max(1) as f64;
        self.rgb.iter().zip(&other.rgb).map(|(a, b)| f64::from(a.abs_diff(*b))).sum::<f64>() / n
    }
}

/// The renderer of one compiled model, showing the named cameras side by side.
pub struct Renderer {
    /// Dropped by hand, before the thread's EGL state is released (see [`Drop`]).
    inner: std::mem::ManuallyDrop<MjRenderer>,
    cameras: Vec<usize>,
}

impl Drop for Renderer {
    /// Frees MuJoCo's rendering context and the EGL context, then releases this thread's EGL
    /// state. EGL only marks a context that is still current for deletion when it is
    /// destroyed; it is freed once no thread has it current. The render thread ends with
    /// it current, so without the release every recording kept its context (~26 MB with
    /// Mesa's software renderer) for the life of the process.
    fn drop(&mut self) {
        // SAFETY: `inner` is dropped exactly once, here, and never used after.
        unsafe { std::mem::ManuallyDrop::drop(&mut self.inner) };
        release_egl_thread();
    }
}

/// `eglReleaseThread()`: returns this thread's EGL state to its initial one, making its
/// current context (if any) not current, which frees a context already destroyed. EGL is
/// the library glutin (under mujoco-rs) loaded at run time; where it is not loaded this
/// does nothing.
fn release_egl_thread() {
    // SAFETY: libEGL.so.1 is already loaded by the renderer (dlopen only takes another
    // reference), and eglReleaseThread has this signature in every EGL since 1.2.
    unsafe {
        let Ok(egl) = libloading::Library::new("libEGL.so.1") else { return };
        let release: libloading::Symbol<'_, unsafe extern "C" fn() -> u32> =
            match egl.get(b"eglReleaseThread\0") {
                Ok(f) => f,
                Err(_) => return,
            };
        if release() == 0 {
            tracing::warn!("eglReleaseThread failed; a recording's EGL context may stay allocated");
        }
    }
}

impl std::fmt::Debug for Renderer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Renderer").field("cameras", &self.cameras).finish_non_exhaustive()
    }
}

impl Renderer {
    /// Opens an offscreen context for `model`. `cameras` are names from [`CAMERAS`] (checked
    /// by the caller's bounds; a name the model lacks is refused here, field `cameras`).
    /// Where no EGL device opens a context this fails with FAILED_PRECONDITION, saying what
    /// to install; nothing else in the process is affected.
    pub fn new(model: &MjModel, cameras: &[String]) -> Result<Self> {
        let ids = cameras
            .iter()
            .map(|name| {
                model.name_to_id(MjtObjBase::mjOBJ_CAMERA, name).ok_or_else(|| {
                    Error::invalid(
                        "cameras",
                        format!("the scene has no camera {}", crate::error::quote(name)),
                    )
                })
            })
            .collect::<Result<Vec<_>>>()?;
        if ids.is_empty() {
            return Err(Error::invalid("cameras", "name at least one camera"));
        }
        let inner = MjRenderer::builder()
            .width(VIEW_WIDTH as u32)
            .height(VIEW_HEIGHT as u32)
            .build(model)
            .map_err(|e| {
                Error::FailedPrecondition(format!(
                    "rendering is not available on this host: no EGL device opened an \
                     OpenGL context ({e}); install Debian's libegl1, libegl-mesa0 and \
                     libgl1-mesa-dri (Mesa's software renderer needs no GPU)"
                ))
            })?;
        let mut inner = inner;
        // As robosuite renders: no collision geoms (group 0; drawn, they flicker through the
        // visual meshes they overlap) and no sites (markers for code, such as the grip
        // site's long green cylinder).
        inner.opts_mut().geomgroup[0] = 0;
        inner.opts_mut().sitegroup = [0; 6];
        Ok(Self { inner: std::mem::ManuallyDrop::new(inner), cameras: ids })
    }

    /// The picture's size: the views side by side.
    pub fn size(&self) -> (usize, usize) {
        (VIEW_WIDTH * self.cameras.len(), VIEW_HEIGHT)
    }

    /// Renders the scene as `data` holds it from every camera, side by side.
    pub fn picture(&mut self, data: &mut MjData<Arc<MjModel>>) -> Result<Image> {
        let (width, height) = self.size();
        let mut picture = Image::filled(width, height, [0, 0, 0]);
        for (k, &camera) in self.cameras.iter().enumerate() {
            self.inner.set_camera(MjvCamera::new_fixed(camera));
            self.inner.sync_data(data).map_err(|e| Error::native("rendering a frame", e))?;
            self.inner.render().map_err(|e| Error::native("rendering a frame", e))?;
            let rgb = self.inner.rgb_flat().expect("RGB rendering is on by default");
            let view = Image { width: VIEW_WIDTH, height: VIEW_HEIGHT, rgb: rgb.to_vec() };
            picture.paste(&view, k * VIEW_WIDTH, 0);
        }
        Ok(picture)
    }
}
