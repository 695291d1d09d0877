//! Recording videos: a policy's episodes with deterministic actions, and recorded
//! trajectories replayed from their observations. Each runs on the calling thread, which
//! makes, uses and drops its own renderer (an EGL context is one thread's): callers give it
//! a thread of its own ([`spawn`]), so rendering never holds a core that training or
//! another call's inference is waiting for.
use super::caption::{Captioner, ReplayCaption, RolloutCaption};
use super::mp4::Mp4Encoder;
use super::render::Renderer;
use crate::error::{Error, Result};
use crate::learn::evaluate::{is_grasp, to_action, to_f32};
use crate::learn::learner::Policy;
use crate::sim::env::EnvConfig;
use crate::sim::registry::CompiledEnv;
use crate::trajectory::Trajectory;

/// One finished video.
#[derive(Debug, Clone, PartialEq)]
pub struct Video {
    /// Its position in the call.
    pub index: usize,
    /// A file name for it (`episode-000.mp4`, `trajectory-003.mp4`).
    pub name: String,
    pub frames: usize,
    pub width: usize,
    pub height: usize,
    pub fps: u32,
    /// A rollout's episode seed, grasp and lift.
    pub seed: u64,
    pub grasped: bool,
    pub lifted: bool,
    /// A replay's mean confidence.
    pub mean_confidence: Option<f64>,
    pub mp4: Vec<u8>,
}

/// What to record a policy's episodes with.
#[derive(Debug, Clone, PartialEq)]
pub struct Rollouts {
    pub episodes: usize,
    pub horizon: usize,
    /// Episode i uses seed `seed_base + i`, as [`crate::learn::evaluate::evaluate`] does, so a
    /// video shows the episode an evaluation of the same seeds scored.
    pub seed_base: u64,
    pub cameras: Vec<String>,
}

/// Records `policy`'s episodes; `each` takes every video as it is finished. `stop` is asked
/// every frame: when it says so the recording ends with CANCELLED.
pub fn rollouts(
    policy: &Policy,
    compiled: &CompiledEnv,
    plan: &Rollouts,
    stop: &dyn Fn() -> bool,
    each: &mut dyn FnMut(Video) -> Result<()>,
) -> Result<()> {
    let mut renderer = Renderer::new(&compiled.model, &plan.cameras)?;
    let captioner = Captioner::new();
    let config = EnvConfig { horizon: plan.horizon, ..EnvConfig::default() };
    let fps = config.control_hz.round() as u32;
    let mut env = compiled.instance(config)?;
    for index in 0..plan.episodes {
        let seed = plan.seed_base.wrapping_add(index as u64);
        let mut obs = env.reset(seed);
        let mut encoder = Mp4Encoder::new(std::io::Cursor::new(Vec::new()), fps)?;
        let (mut grasped, mut lifted, mut size) = (false, false, (0, 0));
        for t in 1..=plan.horizon {
            if stop() {
                return Err(Error::Cancelled);
            }
            let action = to_action(&policy.act_mean(&to_f32(&obs)));
            let step = env.step(&action);
            grasped |= is_grasp(&step);
            lifted |= step.success;
            let picture = renderer.picture(env.data_for_rendering())?;
            let frame = captioner.rollout(
                &picture,
                &RolloutCaption {
                    episode: index,
                    step: t,
                    horizon: plan.horizon,
                    reward: Some(&step.reward),
                    grasped,
                    lifted,
                },
            );
            size = (frame.width, frame.height);
            encoder.push(&frame)?;
            obs = step.observation;
            if lifted {
                break;
            }
        }
        let frames = encoder.frames() as usize;
        let mp4 = encoder.finish()?.into_inner();
        each(Video {
            index,
            name: format!("episode-{index:03}.mp4"),
            frames,
            width: size.0,
            height: size.1,
            fps,
            seed,
            grasped,
            lifted,
            mean_confidence: None,
            mp4,
        })?;
    }
    Ok(())
}

/// One recorded trajectory to replay, with each transition's confidence.
#[derive(Debug, Clone)]
pub struct Replay<'a> {
    /// Its position in the dataset (names the file).
    pub position: usize,
    pub trajectory: &'a Trajectory,
    pub confidence: Vec<f32>,
}

/// Replays recorded trajectories: one frame per transition, the scene posed from the
/// observation before it ([`crate::sim::env::Env::show_observation`]), in the recording's own
/// scene where the trajectory carries it and in `compiled`'s otherwise.
pub fn replays(
    replays: &[Replay<'_>],
    compiled: &CompiledEnv,
    cameras: &[String],
    assets: &std::path::Path,
    stop: &dyn Fn() -> bool,
    each: &mut dyn FnMut(Video) -> Result<()>,
) -> Result<()> {
    let captioner = Captioner::new();
    let fps = EnvConfig::default().control_hz.round() as u32;
    for (index, replay) in replays.iter().enumerate() {
        let trajectory = replay.trajectory;
        if trajectory.state_dim() != compiled.spec.observation_size {
            return Err(Error::invalid(
                "trajectories",
                format!(
                    "trajectory {} has observations of {} numbers, not {}'s {}",
                    replay.position,
                    trajectory.state_dim(),
                    compiled.spec.id,
                    compiled.spec.observation_size
                ),
            ));
        }
        let scene = match &trajectory.model_file {
            Some(xml) => CompiledEnv::recorded(&compiled.spec.id, xml, assets)?,
            None => compiled.clone(),
        };
        let mut renderer = Renderer::new(&scene.model, cameras)?;
        let mut env = scene.instance(EnvConfig::default())?;
        let mut encoder = Mp4Encoder::new(std::io::Cursor::new(Vec::new()), fps)?;
        let mut size = (0, 0);
        let observations = trajectory.observations();
        let dim = trajectory.state_dim();
        for t in 0..trajectory.len() {
            if stop() {
                return Err(Error::Cancelled);
            }
            env.show_observation(&observations[t * dim..(t + 1) * dim])?;
            let picture = renderer.picture(env.data_for_rendering())?;
            let frame = captioner.replay(
                &picture,
                &ReplayCaption {
                    trajectory: replay.position,
                    transition: t,
                    confidence: &replay.confidence,
                },
            );
            size = (frame.width, frame.height);
            encoder.push(&frame)?;
        }
        let frames = encoder.frames() as usize;
        let mean = replay.confidence.iter().map(|&w| f64::from(w)).sum::<f64>()
            / replay.confidence.len().max(1) as f64;
        each(Video {
            index,
            name: format!("trajectory-{:03}.mp4", replay.position),
            frames,
            width: size.0,
            height: size.1,
            fps,
            seed: 0,
            grasped: false,
            lifted: false,
            mean_confidence: Some(mean),
            mp4: encoder.finish()?.into_inner(),
        })?;
    }
    Ok(())
}

/// Runs `work` on a thread of its own (named `render`, at the background priority of
/// [`crate::serving::lower_this_threads_priority`]), returning its result through the join handle: the
/// thread that makes a renderer's EGL context is the one that uses it.
pub fn spawn<T: Send + 'static>(
    work: impl FnOnce() -> Result<T> + Send + 'static,
) -> Result<std::thread::JoinHandle<Result<T>>> {
    std::thread::Builder::new()
        .name("render".to_owned())
        .spawn(move || {
            // Rendering is in software (Mesa's llvmpipe): it yields the cores to Act and
            // Control, and so do the rendering threads Mesa starts from this one.
            crate::serving::lower_this_threads_priority();
            work()
        })
        .map_err(|e| Error::Internal(anyhow::Error::new(e).context("starting a render thread")))
}
