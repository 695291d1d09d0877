//! Streaming videos to the caller: the recording runs on a render thread of its own
//! ([`crate::video::record::spawn`]), each finished video goes out in chunks through a
//! bounded channel, and the recording stops when the caller goes away or the server stops.
//! At most [`RENDER_SLOTS`] recordings run at once; more are refused, not queued.
use std::pin::Pin;
use std::sync::Arc;

use ciql_proto::v1 as pb;
use tokio::sync::mpsc;
use tokio_stream::Stream;
use tokio_stream::StreamExt as _;
use tonic::Status;

use super::Context;
use crate::bounds::video as b;
use crate::error::{Error, Result};
use crate::video::record::{self, Video};
use crate::video::render;

pub type VideoStream = Pin<Box<dyn Stream<Item = Result<pb::VideoChunk, Status>> + Send>>;

/// Recordings at once: each holds a core while it renders (Mesa renders on the CPU).
pub const RENDER_SLOTS: usize = 2;

/// Bytes of video per chunk (well under the message limit).
const CHUNK_BYTES: usize = 256 << 10;

/// The cameras a request names (see [`render::cameras`]).
pub fn cameras(options: Option<&pb::VideoOptions>) -> Result<Vec<String>> {
    render::cameras("video.cameras", options.map(|o| o.cameras.clone()).unwrap_or_default())
}

/// The positions of the trajectories a dataset Render asks for: default the first; each
/// within the dataset's `count`, once, at most [`b::TRAJECTORIES`].
pub fn positions(asked: &[u32], count: usize) -> Result<Vec<usize>> {
    if asked.is_empty() {
        return if count == 0 {
            Err(Error::invalid("trajectories", "the dataset holds no trajectories"))
        } else {
            Ok(vec![0])
        };
    }
    if asked.len() > b::TRAJECTORIES.max {
        return Err(Error::invalid(
            "trajectories",
            format!("{} trajectories; at most {} a call", asked.len(), b::TRAJECTORIES.max),
        ));
    }
    let mut positions = Vec::with_capacity(asked.len());
    for (i, &p) in asked.iter().enumerate() {
        let p = p as usize;
        if p >= count {
            return Err(Error::invalid(
                format!("trajectories[{i}]"),
                format!(
                    "{p} is past the dataset's {count} trajectories (0 to {})",
                    count.saturating_sub(1)
                ),
            ));
        }
        if positions.contains(&p) {
            return Err(Error::invalid(
                format!("trajectories[{i}]"),
                format!("{p} is named twice"),
            ));
        }
        positions.push(p);
    }
    Ok(positions)
}

/// The work of one recording: given `stop` (the caller went away or the server is
/// stopping) and `each` (send one video), record.
pub type Recording =
    Box<dyn FnOnce(&dyn Fn() -> bool, &mut dyn FnMut(Video) -> Result<()>) -> Result<()> + Send>;

/// Starts `work` on a render thread and streams what it records. RESOURCE_EXHAUSTED when
/// [`RENDER_SLOTS`] recordings are running.
pub fn stream(ctx: &Context, work: Recording) -> Result<VideoStream> {
    let slot = Arc::clone(&ctx.render_slots).try_acquire_owned().map_err(|_| {
        Error::ResourceExhausted(format!(
            "{RENDER_SLOTS} videos are being recorded on this server; retry when one is done"
        ))
    })?;
    let (token, cancel_on_drop) = ctx.call_token();
    let (tx, rx) = mpsc::channel::<Result<pb::VideoChunk>>(8);
    record::spawn(move || {
        let _slot = slot;
        let stop = || token.is_cancelled() || tx.is_closed();
        let mut send = |video: Video| -> Result<()> {
            for chunk in chunks(video) {
                tx.blocking_send(Ok(chunk)).map_err(|_| Error::Cancelled)?;
            }
            Ok(())
        };
        if let Err(e) = work(&stop, &mut send) {
            // The caller sees the error as the stream's status (nobody left when cancelled).
            let _ = tx.blocking_send(Err(e));
        }
        Ok(())
    })?;
    let chunks = tokio_stream::wrappers::ReceiverStream::new(rx).map(move |chunk| {
        // Held by the stream: dropping it (the caller went away) cancels the recording.
        let _held = &cancel_on_drop;
        chunk.map_err(Status::from)
    });
    Ok(super::until_stopping(chunks, &ctx.stopping))
}

/// A video as chunks, its summary on the last.
fn chunks(video: Video) -> Vec<pb::VideoChunk> {
    let summary = pb::VideoSummary {
        frames: video.frames as u32,
        width: video.width as u32,
        height: video.height as u32,
        fps: video.fps,
        bytes: video.mp4.len() as u64,
        seed: video.seed,
        grasped: video.grasped,
        lifted: video.lifted,
        mean_confidence: video.mean_confidence,
    };
    let pieces: Vec<&[u8]> = video.mp4.chunks(CHUNK_BYTES).collect();
    let last = pieces.len().saturating_sub(1);
    pieces
        .into_iter()
        .enumerate()
        .map(|(i, data)| pb::VideoChunk {
            index: video.index as u32,
            name: video.name.clone(),
            data: data.to_vec(),
            summary: (i == last).then_some(summary),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cameras_default_to_the_front_view_and_bad_names_are_refused_by_position() {
        assert_eq!(cameras(None).unwrap(), vec!["frontview"]);
        let two = pb::VideoOptions { cameras: vec!["frontview".into(), "sideview".into()] };
        assert_eq!(cameras(Some(&two)).unwrap().len(), 2);
        let bad = pb::VideoOptions { cameras: vec!["frontview".into(), "topview".into()] };
        let err = cameras(Some(&bad)).unwrap_err().to_string();
        assert!(err.starts_with("video.cameras[1]: unknown camera \"topview\""), "{err}");
        let twice = pb::VideoOptions { cameras: vec!["sideview".into(), "sideview".into()] };
        assert!(cameras(Some(&twice)).unwrap_err().to_string().contains("named twice"));
        let three = pb::VideoOptions { cameras: vec!["frontview".into(); 3] };
        assert!(
            cameras(Some(&three)).unwrap_err().to_string().starts_with("video.cameras: 3 cameras")
        );
    }

    #[test]
    fn positions_default_to_the_first_and_are_checked_against_the_dataset() {
        assert_eq!(positions(&[], 3).unwrap(), vec![0]);
        assert_eq!(positions(&[2, 0], 3).unwrap(), vec![2, 0]);
        let err = positions(&[0, 3], 3).unwrap_err().to_string();
        assert_eq!(err, "trajectories[1]: 3 is past the dataset's 3 trajectories (0 to 2)");
        assert!(positions(&[1, 1], 3).unwrap_err().to_string().contains("named twice"));
        assert!(positions(&[0; 21], 30).unwrap_err().to_string().starts_with("trajectories: 21"));
        assert!(positions(&[], 0).is_err());
    }

    #[test]
    fn a_video_goes_out_in_chunks_with_its_summary_on_the_last() {
        let video = Video {
            index: 2,
            name: "episode-002.mp4".into(),
            frames: 60,
            width: 384,
            height: 352,
            fps: 20,
            seed: 9,
            grasped: true,
            lifted: false,
            mean_confidence: None,
            mp4: vec![7; CHUNK_BYTES * 2 + 5],
        };
        let out = chunks(video);
        assert_eq!(out.len(), 3);
        assert!(out[..2].iter().all(|c| c.summary.is_none() && c.data.len() == CHUNK_BYTES));
        let summary = out[2].summary.as_ref().unwrap();
        assert_eq!(
            (summary.frames, summary.bytes, out[2].data.len()),
            (60, CHUNK_BYTES as u64 * 2 + 5, 5)
        );
        assert!(out.iter().all(|c| c.index == 2 && c.name == "episode-002.mp4"));
    }
}
