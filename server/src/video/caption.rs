//! The band under a video's picture: what the frame shows in words and bars. A policy's
//! rollout shows the step, the shaped reward (a bar with the paper's grasp threshold 0.45
//! marked) and its named terms, grasp and lift; a demonstration's replay shows each
//! transition's confidence w as a coloured timeline, the current one marked, so the parts
//! the confidence calls noise stand out.
use ab_glyph::{Font, FontRef, PxScale, ScaleFont, point};

use super::render::Image;

/// The band's height in pixels (a multiple of 16, so the frame stays one for H.264).
pub const BAND_HEIGHT: usize = 64;

const BACKGROUND: [u8; 3] = [24, 24, 28];
const TEXT: [u8; 3] = [235, 235, 235];
const DIM: [u8; 3] = [70, 70, 78];
const MARK: [u8; 3] = [255, 255, 255];
const TEXT_PX: f32 = 13.0;

use crate::learn::evaluate::GRASP_REWARD as GRASP_THRESHOLD;

/// What a rollout's frame says.
#[derive(Debug, Clone, PartialEq)]
pub struct RolloutCaption<'a> {
    pub episode: usize,
    /// Actions taken so far (0 for the first frame, before any).
    pub step: usize,
    pub horizon: usize,
    /// The last action's shaped reward and its named terms (none before the first action).
    pub reward: Option<&'a crate::sim::env::RewardTerms>,
    pub grasped: bool,
    pub lifted: bool,
}

/// What a replayed demonstration's frame says.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplayCaption<'a> {
    pub trajectory: usize,
    /// The transition shown (its state before the action).
    pub transition: usize,
    /// Every transition's confidence, in [0, 1].
    pub confidence: &'a [f32],
}

/// Draws captions (the font is parsed once).
pub struct Captioner {
    font: FontRef<'static>,
}

impl Default for Captioner {
    fn default() -> Self {
        Self::new()
    }
}

impl Captioner {
    pub fn new() -> Self {
        // Hack, a monospace face, so numbers do not shift from frame to frame.
        let font = FontRef::try_from_slice(epaint_default_fonts::HACK_REGULAR)
            .expect("the embedded Hack font parses");
        Self { font }
    }

    /// `picture` with a rollout's band under it.
    pub fn rollout(&self, picture: &Image, c: &RolloutCaption<'_>) -> Image {
        let mut frame = self.with_band(picture);
        let y = picture.height;
        let total = c.reward.map_or(0.0, |r| r.total());
        let outcome = match (c.grasped, c.lifted) {
            (_, true) => "  LIFTED",
            (true, false) => "  GRASPED",
            _ => "",
        };
        let head = format!(
            "episode {}  step {:>3}/{}  reward {:.3}{outcome}",
            c.episode, c.step, c.horizon, total
        );
        self.text(&mut frame, 8, y + 6, &head, TEXT);
        let terms = c.reward.map_or_else(String::new, |r| {
            r.0.iter().map(|(name, v)| format!("{name} {v:.3}")).collect::<Vec<_>>().join("  ")
        });
        self.text(&mut frame, 8, y + 25, &terms, TEXT);
        // The reward bar: [0, 1] across the width, the grasp threshold marked.
        let (x0, w) = (8, frame.width - 16);
        let bar_y = y + 48;
        frame.fill(x0, bar_y, w, 10, DIM);
        let filled = (total.clamp(0.0, 1.0) * w as f64).round() as usize;
        let colour =
            if c.grasped || total >= GRASP_THRESHOLD { [70, 190, 90] } else { [220, 150, 50] };
        frame.fill(x0, bar_y, filled, 10, colour);
        let tick = x0 + (GRASP_THRESHOLD * w as f64).round() as usize;
        frame.fill(tick, bar_y - 3, 2, 16, MARK);
        frame
    }

    /// `picture` with a replay's band under it.
    pub fn replay(&self, picture: &Image, c: &ReplayCaption<'_>) -> Image {
        let mut frame = self.with_band(picture);
        let y = picture.height;
        let n = c.confidence.len();
        let w_now = c.confidence.get(c.transition).copied();
        let head = format!(
            "trajectory {}  transition {:>3}/{}  w {}",
            c.trajectory,
            c.transition,
            n,
            w_now.map_or_else(|| "-".to_owned(), |w| format!("{w:.2}")),
        );
        self.text(&mut frame, 8, y + 6, &head, TEXT);
        self.text(&mut frame, 8, y + 25, "confidence w: red 0 .. green 1", TEXT);
        // The timeline: one column span per transition, coloured by its confidence.
        let (x0, w) = (8, frame.width - 16);
        let bar_y = y + 46;
        frame.fill(x0, bar_y, w, 12, DIM);
        for (t, &conf) in c.confidence.iter().enumerate() {
            let (a, b) = (x0 + t * w / n.max(1), x0 + (t + 1) * w / n.max(1));
            frame.fill(a, bar_y, (b - a).max(1), 12, confidence_colour(conf));
        }
        if let Some(offset) = (c.transition.min(n) * w).checked_div(n) {
            let cursor = x0 + offset;
            frame.fill(cursor.saturating_sub(1), bar_y - 4, 3, 20, MARK);
        }
        frame
    }

    fn with_band(&self, picture: &Image) -> Image {
        let mut frame = Image::filled(picture.width, picture.height + BAND_HEIGHT, BACKGROUND);
        frame.paste(picture, 0, 0);
        frame
    }

    /// Writes `text` with its top-left corner at (`x`, `y`), blending by glyph coverage.
    fn text(&self, image: &mut Image, x: usize, y: usize, text: &str, colour: [u8; 3]) {
        let scale = PxScale::from(TEXT_PX);
        let scaled = self.font.as_scaled(scale);
        let mut pen = x as f32;
        let baseline = y as f32 + scaled.ascent();
        for ch in text.chars() {
            let id = scaled.glyph_id(ch);
            let glyph = id.with_scale_and_position(scale, point(pen, baseline));
            pen += scaled.h_advance(id);
            let Some(outline) = self.font.outline_glyph(glyph) else { continue };
            let bounds = outline.px_bounds();
            outline.draw(|gx, gy, coverage| {
                let (px, py) =
                    (bounds.min.x as i64 + i64::from(gx), bounds.min.y as i64 + i64::from(gy));
                if px < 0 || py < 0 || px as usize >= image.width || py as usize >= image.height {
                    return;
                }
                let i = (py as usize * image.width + px as usize) * 3;
                for (k, &c) in colour.iter().enumerate() {
                    let under = f32::from(image.rgb[i + k]);
                    image.rgb[i + k] =
                        (under + (f32::from(c) - under) * coverage.clamp(0.0, 1.0)) as u8;
                }
            });
        }
    }
}

/// Red (w = 0) through yellow (0.5) to green (1).
pub fn confidence_colour(w: f32) -> [u8; 3] {
    let w = if w.is_finite() { w.clamp(0.0, 1.0) } else { 0.0 };
    if w < 0.5 {
        [220, (60.0 + 380.0 * w) as u8, 50]
    } else {
        [(220.0 - 300.0 * (w - 0.5)) as u8, 250 - (30.0 * (w - 0.5)) as u8, 60]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_confidence_colours_run_red_to_green() {
        assert_eq!(confidence_colour(0.0), [220, 60, 50]);
        assert_eq!(confidence_colour(1.0), [70, 235, 60]);
        assert_eq!(confidence_colour(f32::NAN), confidence_colour(0.0));
        let mid = confidence_colour(0.5);
        assert!(mid[0] > 200 && mid[1] > 200, "{mid:?}");
    }

    #[test]
    fn a_band_is_added_under_the_picture_with_its_text_drawn() {
        let picture = Image::filled(384, 288, [100, 100, 100]);
        let captioner = Captioner::new();
        let terms = crate::sim::env::RewardTerms(vec![("reaching", 0.3), ("grasping", 0.11)]);
        let frame = captioner.rollout(
            &picture,
            &RolloutCaption {
                episode: 1,
                step: 5,
                horizon: 60,
                reward: Some(&terms),
                grasped: false,
                lifted: false,
            },
        );
        assert_eq!((frame.width, frame.height), (384, 288 + BAND_HEIGHT));
        // The picture is untouched; the band holds text (bright pixels) and the bar.
        assert_eq!(&frame.rgb[..384 * 288 * 3], &picture.rgb[..]);
        let band = &frame.rgb[384 * 288 * 3..];
        assert!(band.chunks(3).filter(|p| p[0] > 200 && p[1] > 200).count() > 200);
        let confidence = [0.0, 0.5, 1.0, 1.0];
        let replay = captioner.replay(
            &picture,
            &ReplayCaption { trajectory: 0, transition: 2, confidence: &confidence },
        );
        assert_ne!(replay, frame);
        // The timeline's first quarter is red, its last green.
        let row = 288 + 46 + 6;
        let at = |x: usize| &replay.rgb[(row * 384 + x) * 3..(row * 384 + x) * 3 + 3];
        assert_eq!(at(20), &confidence_colour(0.0)[..]);
        assert_eq!(at(370), &confidence_colour(1.0)[..]);
    }
}
