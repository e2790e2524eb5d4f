//! Frames of the scene in the reference's colours (pygame + pymunk debug draw, shared
//! docs/pusht_env.md §5): the goal T light green, walls light grey, the T slate grey with a
//! darker 4 px outline, the pusher royal blue with a lighter inner disc. PNG frames and GIF
//! episodes.

use std::io::BufWriter;
use std::path::Path;

use crate::error::SimError;
use crate::pusht::{AGENT_RADIUS, PushT};
use crate::vec2::Vec2;

const WORLD: f64 = 512.0;
const WHITE: [u8; 3] = [255, 255, 255];
const GOAL: [u8; 3] = [144, 238, 144];
const WALL: [u8; 3] = [211, 211, 211];
const BLOCK_FILL: [u8; 3] = [142, 163, 183];
const BLOCK_LINE: [u8; 3] = [119, 136, 153];
const AGENT: [u8; 3] = [65, 105, 225];
const AGENT_INNER: [u8; 3] = [78, 126, 255];

/// An RGB image, rows top to bottom (image row = world y).
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// `height × width × 3` bytes.
    pub rgb: Vec<u8>,
}

impl Frame {
    fn new(width: usize, height: usize) -> Self {
        Self { width, height, rgb: [WHITE; 1].repeat(width * height).concat() }
    }

    /// Paints every pixel whose centre (in world units) satisfies `inside`, within `bounds`.
    fn paint(&mut self, bounds: (Vec2, Vec2), color: [u8; 3], inside: impl Fn(Vec2) -> bool) {
        let scale = self.width as f64 / WORLD;
        let lo = |v: f64| ((v * scale).floor().max(0.0)) as usize;
        let (x0, y0) = (lo(bounds.0.x), lo(bounds.0.y));
        let (x1, y1) = (
            ((bounds.1.x * scale).ceil() as usize).min(self.width),
            ((bounds.1.y * scale).ceil() as usize).min(self.height),
        );
        for py in y0..y1 {
            for px in x0..x1 {
                let world = Vec2::new((px as f64 + 0.5) / scale, (py as f64 + 0.5) / scale);
                if inside(world) {
                    let at = 3 * (py * self.width + px);
                    self.rgb[at..at + 3].copy_from_slice(&color);
                }
            }
        }
    }

    fn polygon(&mut self, poly: &[Vec2], color: [u8; 3]) {
        let n = poly.len();
        self.paint(extent(poly, 0.0), color, |p| {
            (0..n).all(|i| (poly[(i + 1) % n] - poly[i]).cross(p - poly[i]) >= 0.0)
        });
    }

    fn capsule(&mut self, a: Vec2, b: Vec2, radius: f64, color: [u8; 3]) {
        self.paint(extent(&[a, b], radius), color, |p| segment_distance(p, a, b) <= radius);
    }

    fn outline(&mut self, poly: &[Vec2], width: f64, color: [u8; 3]) {
        for i in 0..poly.len() {
            self.capsule(poly[i], poly[(i + 1) % poly.len()], width / 2.0, color);
        }
    }

    /// The frames side by side, `columns` per row, on white.
    pub fn tile(frames: &[Frame], columns: usize) -> Frame {
        let (w, h) = (frames[0].width, frames[0].height);
        let rows = frames.len().div_ceil(columns.max(1));
        let mut out = Frame::new(w * columns, h * rows);
        for (k, frame) in frames.iter().enumerate() {
            let (ox, oy) = ((k % columns) * w, (k / columns) * h);
            for y in 0..h {
                let src = &frame.rgb[3 * y * w..3 * (y + 1) * w];
                let at = 3 * ((oy + y) * out.width + ox);
                out.rgb[at..at + 3 * w].copy_from_slice(src);
            }
        }
        out
    }

    /// Writes the frame as PNG (to a temporary file, then renamed).
    pub fn write_png(&self, path: &Path) -> Result<(), SimError> {
        write_atomic(path, |file| {
            let mut encoder = png::Encoder::new(file, self.width as u32, self.height as u32);
            encoder.set_color(png::ColorType::Rgb);
            encoder.set_depth(png::BitDepth::Eight);
            let mut writer = encoder.write_header().map_err(|e| e.to_string())?;
            writer.write_image_data(&self.rgb).map_err(|e| e.to_string())
        })
    }
}

/// Writes `frames` as a looping GIF, `delay` hundredths of a second per frame.
pub fn write_gif(path: &Path, frames: &[Frame], delay: u16) -> Result<(), SimError> {
    write_atomic(path, |file| {
        let (w, h) = (frames[0].width as u16, frames[0].height as u16);
        let mut encoder = gif::Encoder::new(file, w, h, &[]).map_err(|e| e.to_string())?;
        encoder.set_repeat(gif::Repeat::Infinite).map_err(|e| e.to_string())?;
        for frame in frames {
            let mut gif_frame = gif::Frame::from_rgb_speed(w, h, &frame.rgb, 10);
            gif_frame.delay = delay;
            encoder.write_frame(&gif_frame).map_err(|e| e.to_string())?;
        }
        Ok(())
    })
}

fn write_atomic(
    path: &Path,
    write: impl FnOnce(BufWriter<std::fs::File>) -> Result<(), String>,
) -> Result<(), SimError> {
    let io = |e: String| SimError::Io { path: path.to_path_buf(), message: e };
    let tmp = path.with_extension("tmp");
    let file = std::fs::File::create(&tmp).map_err(|e| io(e.to_string()))?;
    write(BufWriter::new(file)).map_err(io)?;
    std::fs::rename(&tmp, path).map_err(|e| io(e.to_string()))
}

fn extent(points: &[Vec2], pad: f64) -> (Vec2, Vec2) {
    let (mut lo, mut hi) =
        (Vec2::new(f64::INFINITY, f64::INFINITY), Vec2::new(f64::NEG_INFINITY, f64::NEG_INFINITY));
    for p in points {
        lo = Vec2::new(lo.x.min(p.x - pad), lo.y.min(p.y - pad));
        hi = Vec2::new(hi.x.max(p.x + pad), hi.y.max(p.y + pad));
    }
    (lo, hi)
}

fn segment_distance(p: Vec2, a: Vec2, b: Vec2) -> f64 {
    let ab = b - a;
    let t = ((p - a).dot(ab) / ab.length_sq()).clamp(0.0, 1.0);
    (p - (a + ab * t)).length()
}

impl PushT {
    /// The scene as a `size × size` frame.
    pub fn render(&self, size: usize) -> Frame {
        let mut frame = Frame::new(size, size);
        for piece in self.goal_polygons() {
            frame.polygon(&piece, GOAL);
        }
        for (a, b) in crate::pusht::wall_segments() {
            frame.capsule(a, b, 2.0, WALL);
        }
        let pieces = self.block_polygons();
        for piece in &pieces {
            frame.polygon(piece, BLOCK_FILL);
        }
        for piece in &pieces {
            frame.outline(piece, 4.0, BLOCK_LINE);
        }
        let s = self.state();
        let centre = Vec2::new(s[0], s[1]);
        frame.paint(extent(&[centre], AGENT_RADIUS), AGENT, |p| {
            (p - centre).length() <= AGENT_RADIUS
        });
        frame.paint(extent(&[centre], 11.0), AGENT_INNER, |p| (p - centre).length() <= 11.0);
        frame
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pixel(frame: &Frame, x: f64, y: f64) -> [u8; 3] {
        let scale = frame.width as f64 / WORLD;
        let at = 3 * ((y * scale) as usize * frame.width + (x * scale) as usize);
        frame.rgb[at..at + 3].try_into().unwrap()
    }

    #[test]
    fn frames_show_the_scene_in_the_reference_colours() {
        let env = PushT::new([100.0, 100.0, 256.0, 380.0, 0.0]);
        let frame = env.render(512);
        assert_eq!(pixel(&frame, 100.0, 100.0), AGENT_INNER);
        assert_eq!(pixel(&frame, 100.0, 113.0), AGENT);
        assert_eq!(pixel(&frame, 256.0, 395.0), BLOCK_FILL, "inside the bar");
        assert_eq!(pixel(&frame, 256.0, 380.5), BLOCK_LINE, "on the bar's outer edge");
        assert_eq!(pixel(&frame, 245.0, 267.0), GOAL, "inside the goal bar");
        assert_eq!(pixel(&frame, 5.0, 300.0), WALL);
        assert_eq!(pixel(&frame, 450.0, 100.0), WHITE);
        let small = env.render(96);
        assert_eq!((small.width, small.rgb.len()), (96, 96 * 96 * 3));
        let grid = Frame::tile(&[small.clone(), small.clone(), small], 2);
        assert_eq!((grid.width, grid.height), (192, 192));
    }
}
