//! `ciqld frame`: one frame of a video ciql wrote, as a PNG (for a README, a report, or a
//! look without a video player).
use std::path::PathBuf;

use anyhow::Context as _;

/// Writes one frame of an MP4 video (as `--video` writes them) to a PNG file.
#[derive(Debug, clap::Args)]
pub struct FrameArgs {
    /// The video.
    #[arg(long)]
    pub video: PathBuf,
    /// The frame's position, from 0; negative counts from the end (-1: the last).
    #[arg(long, default_value_t = -1, allow_negative_numbers = true)]
    pub at: i64,
    /// The PNG to write.
    #[arg(long)]
    pub out: PathBuf,
}

impl FrameArgs {
    pub fn run(&self) -> anyhow::Result<()> {
        let bytes = std::fs::read(&self.video)
            .with_context(|| format!("reading {}", self.video.display()))?;
        let decoded = crate::video::mp4::decode(&bytes)?;
        let n = decoded.frames.len() as i64;
        let at = if self.at < 0 { n + self.at } else { self.at };
        let frame = usize::try_from(at)
            .ok()
            .and_then(|i| decoded.frames.get(i))
            .with_context(|| format!("--at {}: the video has {n} frames", self.at))?;
        let mut png = Vec::new();
        {
            use mujoco_rs::renderer::png;
            let mut encoder = png::Encoder::new(&mut png, frame.width as u32, frame.height as u32);
            encoder.set_color(png::ColorType::Rgb);
            encoder.set_depth(png::BitDepth::Eight);
            encoder.set_compression(png::Compression::High);
            let mut writer = encoder.write_header()?;
            writer.write_image_data(&frame.rgb)?;
        }
        super::write_atomically(&self.out, &png)?;
        println!(
            "wrote {} (frame {at} of {n}, {}x{})",
            self.out.display(),
            frame.width,
            frame.height
        );
        Ok(())
    }
}
