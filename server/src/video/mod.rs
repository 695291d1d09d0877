//! Videos of what the arm does (domain): a trained policy's episodes and recorded
//! demonstrations replayed, each frame captioned, as H.264 MP4 files.
//!
//! - [`render`]: MuJoCo's offscreen renderer on EGL (a GPU's, or Mesa's software device),
//!   fixed cameras side by side, and the [`render::Image`] every stage passes on.
//! - [`caption`]: the band under each picture (step, shaped reward and terms, grasp and
//!   lift; or a replay's confidence timeline).
//! - [`mp4`](self::mp4): encoding (OpenH264 built from source, the `mp4` container; no system library)
//!   and decoding back.
//! - [`record`]: rollouts and replays, on a thread of their own.
//!
//! Knows nothing of gRPC or the store: the api streams what [`record`] hands out.
pub mod caption;
pub mod mp4;
pub mod record;
pub mod render;
