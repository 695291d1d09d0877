//! H.264 in MP4, with no system library: OpenH264 (Cisco's encoder, built from source by the
//! `openh264` crate) makes the stream, the `mp4` crate writes the container. Every frame is
//! encoded (frame skipping off), one sample each, at the environment's control rate, so a
//! video has exactly one frame per rendered step and plays in real time.
//!
//! [`decode`] reads such a file back to pictures (the tests check what was written).
use std::io::{Cursor, Seek, Write};

use openh264::OpenH264API;
use openh264::encoder::{Encoder, EncoderConfig, FrameRate, FrameType, QpRange, RateControlMode};
use openh264::formats::{RgbSliceU8, YUVBuffer, YUVSource as _};

use super::render::Image;
use crate::error::{Error, Result};

/// The movie's and the track's clock: ticks per second.
const TIMESCALE: u32 = 1000;

/// The quantiser: 0 is lossless, 51 the coarsest; 26 is H.264's customary middle.
const QP: u8 = 26;

/// NAL unit types (H.264 Table 7-1) the muxer handles apart from the picture data.
const NAL_IDR: u8 = 5;
const NAL_SPS: u8 = 7;
const NAL_PPS: u8 = 8;

/// Writes frames of one size as an MP4 to `out`.
pub struct Mp4Encoder<W: Write + Seek> {
    encoder: Encoder,
    out: Option<W>,
    mp4: Option<mp4::Mp4Writer<W>>,
    size: Option<(usize, usize)>,
    fps: u32,
    frames: u64,
}

impl<W: Write + Seek> Mp4Encoder<W> {
    /// An encoder for a video at `fps` frames a second (the env's control rate, 20).
    pub fn new(out: W, fps: u32) -> Result<Self> {
        // Rate control off (a constant quality; every frame kept: with rate control on, only
        // skipping frames could hold a bitrate) at QP 26, about 15 kB a frame of a scene.
        let config = EncoderConfig::new()
            .max_frame_rate(FrameRate::from_hz(fps as f32))
            .rate_control_mode(RateControlMode::Off)
            .qp(QpRange::new(QP, QP))
            .skip_frames(false);
        let encoder = Encoder::with_api_config(OpenH264API::from_source(), config)
            .map_err(|e| Error::native("starting the H.264 encoder", e))?;
        Ok(Self { encoder, out: Some(out), mp4: None, size: None, fps: fps.max(1), frames: 0 })
    }

    /// Frames written so far.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// Encodes one frame (every frame of a video has the first one's size).
    pub fn push(&mut self, frame: &Image) -> Result<()> {
        let size = (frame.width, frame.height);
        if *self.size.get_or_insert(size) != size
            || !size.0.is_multiple_of(2)
            || !size.1.is_multiple_of(2)
        {
            return Err(Error::Internal(anyhow::anyhow!(
                "video frame of {}x{} after {:?} (sizes must be even and constant)",
                size.0,
                size.1,
                self.size
            )));
        }
        let yuv = YUVBuffer::from_rgb_source(RgbSliceU8::new(&frame.rgb, size));
        debug_assert_eq!(yuv.dimensions(), size);
        let stream = self.encoder.encode(&yuv).map_err(|e| Error::native("encoding a frame", e))?;
        if matches!(stream.frame_type(), FrameType::Skip | FrameType::Invalid) {
            return Err(Error::Internal(anyhow::anyhow!("the H.264 encoder skipped a frame")));
        }
        // Annex B NAL units in; parameter sets to the track's header, the rest length-prefixed.
        let (mut sps, mut pps, mut sample, mut sync) = (None, None, Vec::new(), false);
        for l in 0..stream.num_layers() {
            let layer = stream.layer(l).expect("layer index in range");
            for n in 0..layer.nal_count() {
                let nal = strip_start_code(layer.nal_unit(n).expect("NAL index in range"));
                let Some(&header) = nal.first() else { continue };
                match header & 0x1f {
                    NAL_SPS => sps = Some(nal.to_vec()),
                    NAL_PPS => pps = Some(nal.to_vec()),
                    kind => {
                        sync |= kind == NAL_IDR;
                        sample.extend_from_slice(&(nal.len() as u32).to_be_bytes());
                        sample.extend_from_slice(nal);
                    }
                }
            }
        }
        if self.mp4.is_none() {
            let (Some(sps), Some(pps)) = (sps, pps) else {
                return Err(Error::Internal(anyhow::anyhow!(
                    "the H.264 encoder's first frame carried no parameter sets"
                )));
            };
            self.mp4 = Some(self.start(size, sps, pps)?);
        }
        let duration = TIMESCALE / self.fps;
        let sample = mp4::Mp4Sample {
            start_time: self.frames * u64::from(duration),
            duration,
            rendering_offset: 0,
            is_sync: sync,
            bytes: sample.into(),
        };
        let mp4 = self.mp4.as_mut().expect("started above");
        mp4.write_sample(1, &sample).map_err(mux_error)?;
        self.frames += 1;
        Ok(())
    }

    fn start(
        &mut self,
        (w, h): (usize, usize),
        sps: Vec<u8>,
        pps: Vec<u8>,
    ) -> Result<mp4::Mp4Writer<W>> {
        let config = mp4::Mp4Config {
            major_brand: "isom".parse().expect("a four-character code"),
            minor_version: 512,
            compatible_brands: ["isom", "iso2", "avc1", "mp41"]
                .iter()
                .map(|b| b.parse().expect("a four-character code"))
                .collect(),
            timescale: TIMESCALE,
        };
        let out = self.out.take().expect("started once");
        let mut writer = mp4::Mp4Writer::write_start(out, &config).map_err(mux_error)?;
        writer
            .add_track(&mp4::TrackConfig {
                track_type: mp4::TrackType::Video,
                timescale: TIMESCALE,
                language: "und".to_owned(),
                media_conf: mp4::MediaConfig::AvcConfig(mp4::AvcConfig {
                    width: w as u16,
                    height: h as u16,
                    seq_param_set: sps,
                    pic_param_set: pps,
                }),
            })
            .map_err(mux_error)?;
        Ok(writer)
    }

    /// Writes the container's index and returns the output.
    pub fn finish(self) -> Result<W> {
        let Some(mut mp4) = self.mp4 else {
            return Err(Error::Internal(anyhow::anyhow!("a video needs at least one frame")));
        };
        mp4.write_end().map_err(mux_error)?;
        Ok(mp4.into_writer())
    }
}

/// Encodes `frames` at `fps` into MP4 bytes.
pub fn encode(frames: &[Image], fps: u32) -> Result<Vec<u8>> {
    let mut encoder = Mp4Encoder::new(Cursor::new(Vec::new()), fps)?;
    for frame in frames {
        encoder.push(frame)?;
    }
    Ok(encoder.finish()?.into_inner())
}

/// A decoded MP4's pictures and the frame rate its track declares.
#[derive(Debug)]
pub struct Decoded {
    pub frames: Vec<Image>,
    pub fps: f64,
}

/// Reads an H.264 MP4 back to pictures (every sample of its video track, in order).
pub fn decode(bytes: &[u8]) -> Result<Decoded> {
    use openh264::decoder::{Decoder, DecoderConfig, Flush};
    let bad = |what: &str| Error::invalid("video", what.to_owned());
    let mut reader = mp4::Mp4Reader::read_header(Cursor::new(bytes), bytes.len() as u64)
        .map_err(|e| bad(&format!("not an MP4: {e}")))?;
    let (id, width, height, fps, prefix, samples) = {
        let (id, track) = reader
            .tracks()
            .iter()
            .find(|(_, t)| matches!(t.media_type(), Ok(mp4::MediaType::H264)))
            .ok_or_else(|| bad("no H.264 track"))?;
        let mut prefix = Vec::new();
        for set in [track.sequence_parameter_set(), track.picture_parameter_set()] {
            prefix.extend_from_slice(&[0, 0, 0, 1]);
            prefix.extend_from_slice(set.map_err(|e| bad(&format!("parameter sets: {e}")))?);
        }
        let (w, h) = (usize::from(track.width()), usize::from(track.height()));
        (*id, w, h, track.frame_rate(), prefix, track.sample_count())
    };
    let config = DecoderConfig::new().flush_after_decode(Flush::NoFlush);
    let mut decoder = Decoder::with_api_config(OpenH264API::from_source(), config)
        .map_err(|e| Error::native("starting the H.264 decoder", e))?;
    let mut frames = Vec::new();
    let mut rgb = vec![0u8; width * height * 3];
    for i in 1..=samples {
        let Some(sample) =
            reader.read_sample(id, i).map_err(|e| bad(&format!("sample {i}: {e}")))?
        else {
            continue;
        };
        // Length-prefixed NAL units back to Annex B, the parameter sets before each keyframe.
        let mut packet = if sample.is_sync { prefix.clone() } else { Vec::new() };
        let mut rest = &sample.bytes[..];
        while rest.len() >= 4 {
            let len = u32::from_be_bytes([rest[0], rest[1], rest[2], rest[3]]) as usize;
            let nal = rest.get(4..4 + len).ok_or_else(|| bad("a NAL unit runs past its sample"))?;
            packet.extend_from_slice(&[0, 0, 0, 1]);
            packet.extend_from_slice(nal);
            rest = &rest[4 + len..];
        }
        if let Some(yuv) = decoder.decode(&packet).map_err(|e| bad(&format!("sample {i}: {e}")))? {
            yuv.write_rgb8(&mut rgb);
            frames.push(Image { width, height, rgb: rgb.clone() });
        }
    }
    for yuv in decoder.flush_remaining().map_err(|e| bad(&format!("flushing: {e}")))? {
        yuv.write_rgb8(&mut rgb);
        frames.push(Image { width, height, rgb: rgb.clone() });
    }
    Ok(Decoded { frames, fps })
}

fn strip_start_code(nal: &[u8]) -> &[u8] {
    nal.strip_prefix(&[0, 0, 0, 1]).or_else(|| nal.strip_prefix(&[0, 0, 1])).unwrap_or(nal)
}

fn mux_error(e: mp4::Error) -> Error {
    Error::native("writing the MP4 container", e)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A square that moves right, on a gradient.
    fn frames(n: usize) -> Vec<Image> {
        (0..n)
            .map(|t| {
                let mut img = Image::filled(64, 48, [0, 0, 0]);
                for (i, px) in img.rgb.chunks_mut(3).enumerate() {
                    px.copy_from_slice(&[(i % 64 * 4) as u8, (i / 64 * 5) as u8, 90]);
                }
                img.fill(4 + 6 * t, 16, 12, 12, [250, 250, 250]);
                img
            })
            .collect()
    }

    #[test]
    fn a_video_decodes_back_to_as_many_frames_as_went_in_and_they_match() {
        let input = frames(7);
        let bytes = encode(&input, 20).unwrap();
        assert_eq!(&bytes[4..8], b"ftyp");
        let decoded = decode(&bytes).unwrap();
        assert_eq!(decoded.frames.len(), 7);
        assert!((decoded.fps - 20.0).abs() < 1e-6, "{}", decoded.fps);
        for (a, b) in input.iter().zip(&decoded.frames) {
            assert_eq!((a.width, a.height), (b.width, b.height));
            // Lossy, but close: mean error per byte a few levels out of 255.
            assert!(a.mean_abs_diff(b) < 6.0, "{}", a.mean_abs_diff(b));
        }
        // The moving square is where it was drawn: frames differ from each other.
        assert!(decoded.frames[0].mean_abs_diff(&decoded.frames[6]) > 2.0);
    }

    #[test]
    fn frames_of_another_size_or_none_are_refused() {
        let mut encoder = Mp4Encoder::new(Cursor::new(Vec::new()), 20).unwrap();
        encoder.push(&Image::filled(64, 48, [1, 2, 3])).unwrap();
        assert!(encoder.push(&Image::filled(48, 48, [1, 2, 3])).is_err());
        assert!(encode(&[], 20).is_err());
        assert!(decode(b"not a video").is_err());
    }
}
