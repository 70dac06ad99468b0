//! Pictures of the scene: an RGB canvas that embedded-graphics draws on (boxes, lines, a bitmap font, so no system
//! font is needed), encoded as GIF frames (a fixed palette) or PNG files.

use std::convert::Infallible;
use std::path::Path;

use embedded_graphics::mono_font::MonoTextStyle;
use embedded_graphics::mono_font::ascii::FONT_6X10;
use embedded_graphics::pixelcolor::Rgb888;
use embedded_graphics::prelude::*;
use embedded_graphics::primitives::{Line, PrimitiveStyle, PrimitiveStyleBuilder, Rectangle};
use embedded_graphics::text::{Baseline, Text};
use vsn_common::ScenarioConfig;
use vsn_common::eval::policy_seed;
use vsn_common::policy::Policy;
use vsn_common::sim::{Aabb, Action, Episode};

use crate::tensorboard::Png;

/// A picture that could not be written.
#[derive(Debug, thiserror::Error)]
pub enum DrawError {
    /// The file could not be created.
    #[error("cannot create {}: {source}", path.display())]
    Create {
        /// The file.
        path: std::path::PathBuf,
        /// What the OS said.
        source: std::io::Error,
    },
    /// PNG encoding or writing failed.
    #[error("cannot write the PNG: {0}")]
    Png(#[from] png::EncodingError),
    /// GIF encoding or writing failed.
    #[error("cannot write the GIF: {0}")]
    Gif(#[from] gif::EncodingError),
}

/// The result of drawing and writing pictures.
pub type Result<T, E = DrawError> = std::result::Result<T, E>;

fn create(path: &Path) -> Result<std::fs::File> {
    std::fs::File::create(path).map_err(|source| DrawError::Create { path: path.to_owned(), source })
}

/// Every colour a picture uses; GIF frames index into it.
pub const PALETTE: [Rgb888; 8] = [
    Rgb888::new(255, 255, 255), // background
    Rgb888::new(200, 225, 255), // sensor view
    Rgb888::new(40, 90, 220),   // sensor outline, other sensors
    Rgb888::new(0, 200, 220),   // the controlled sensor
    Rgb888::new(0, 0, 0),       // uncaptured object
    Rgb888::new(0, 170, 60),    // captured object, positive contribution
    Rgb888::new(220, 30, 30),   // negative contribution
    Rgb888::new(70, 70, 70),    // text and frame
];
/// Background.
pub const WHITE: Rgb888 = PALETTE[0];
/// A sensor's view.
pub const VIEW: Rgb888 = PALETTE[1];
/// Sensor outlines.
pub const BLUE: Rgb888 = PALETTE[2];
/// The controlled sensor.
pub const CYAN: Rgb888 = PALETTE[3];
/// Uncaptured objects.
pub const BLACK: Rgb888 = PALETTE[4];
/// Captured objects; positive contributions.
pub const GREEN: Rgb888 = PALETTE[5];
/// Negative contributions.
pub const RED: Rgb888 = PALETTE[6];
/// Text.
pub const GREY: Rgb888 = PALETTE[7];

/// Pixels above the scene for the caption.
pub const HEADER: u32 = 16;

/// An RGB picture: a caption strip on top of a square scene.
pub struct Canvas {
    side: u32,
    width: u32,
    height: u32,
    pixels: Vec<Rgb888>,
}

impl OriginDimensions for Canvas {
    fn size(&self) -> Size {
        Size::new(self.width, self.height)
    }
}

impl DrawTarget for Canvas {
    type Color = Rgb888;
    type Error = Infallible;

    fn draw_iter<I: IntoIterator<Item = Pixel<Rgb888>>>(&mut self, pixels: I) -> Result<(), Infallible> {
        let (width, height) = (self.width as i32, self.height as i32);
        for Pixel(point, color) in pixels {
            if (0..width).contains(&point.x) && (0..height).contains(&point.y) {
                self.pixels[(point.y * width + point.x) as usize] = color;
            }
        }
        Ok(())
    }
}

impl Canvas {
    /// A white canvas with a scene `side` pixels square.
    pub fn new(side: u32) -> Self {
        Self { side, width: side, height: side + HEADER, pixels: vec![WHITE; (side * (side + HEADER)) as usize] }
    }

    /// A white canvas of any size, for charts drawn in pixel coordinates.
    pub fn blank(width: u32, height: u32) -> Self {
        Self { side: width.min(height), width, height, pixels: vec![WHITE; (width * height) as usize] }
    }

    /// Width and height in pixels.
    pub fn dimensions(&self) -> (u32, u32) {
        (self.width, self.height)
    }

    /// A polyline through pixel points.
    pub fn polyline(&mut self, points: &[Point], color: Rgb888, width: u32) {
        for pair in points.windows(2) {
            let _ = Line::new(pair[0], pair[1]).into_styled(PrimitiveStyle::with_stroke(color, width)).draw(self);
        }
    }

    /// Text with its top-left corner at a pixel point.
    pub fn text(&mut self, at: Point, text: &str, color: Rgb888) {
        let _ = Text::with_baseline(text, at, MonoTextStyle::new(&FONT_6X10, color), Baseline::Top).draw(self);
    }

    /// A scene point ([-1, 1], y up) in pixels.
    pub fn point(&self, (x, y): (f64, f64)) -> Point {
        let side = f64::from(self.side);
        Point::new(((x + 1.0) / 2.0 * side).round() as i32, ((1.0 - y) / 2.0 * side).round() as i32 + HEADER as i32)
    }

    fn rectangle(&self, bbox: &Aabb) -> Rectangle {
        let top_left = self.point((bbox.x0, bbox.y1));
        let bottom_right = self.point((bbox.x1, bbox.y0));
        Rectangle::with_corners(top_left, bottom_right)
    }

    /// A box, filled and/or outlined.
    pub fn draw_box(&mut self, bbox: &Aabb, fill: Option<Rgb888>, stroke: Option<Rgb888>) {
        let mut style = PrimitiveStyleBuilder::new();
        if let Some(fill) = fill {
            style = style.fill_color(fill);
        }
        if let Some(stroke) = stroke {
            style = style.stroke_color(stroke).stroke_width(1);
        }
        let _ = self.rectangle(bbox).into_styled(style.build()).draw(self);
    }

    /// A line between two scene points.
    pub fn draw_line(&mut self, from: (f64, f64), to: (f64, f64), color: Rgb888, width: u32) {
        let _ = Line::new(self.point(from), self.point(to))
            .into_styled(PrimitiveStyle::with_stroke(color, width))
            .draw(self);
    }

    /// The caption in the strip on top.
    pub fn caption(&mut self, text: &str) {
        let style = MonoTextStyle::new(&FONT_6X10, GREY);
        let _ = Text::with_baseline(text, Point::new(4, 3), style, Baseline::Top).draw(self);
        let _ = Line::new(Point::new(0, HEADER as i32 - 1), Point::new(self.width as i32, HEADER as i32 - 1))
            .into_styled(PrimitiveStyle::with_stroke(GREY, 1))
            .draw(self);
    }

    /// The scene as Fig. 1 draws it: sensor views as light boxes, uncaptured objects black, captured ones green.
    pub fn draw_scene(&mut self, episode: &Episode) {
        for sensor in episode.sensors() {
            self.draw_box(&sensor.view, Some(VIEW), Some(BLUE));
        }
        for object in episode.present_objects() {
            self.draw_box(&object.bbox, Some(if object.captured { GREEN } else { BLACK }), None);
        }
    }

    /// Palette indices of the pixels (every colour drawn is in [`PALETTE`]).
    pub fn indices(&self) -> Vec<u8> {
        self.pixels.iter().map(|c| PALETTE.iter().position(|p| p == c).unwrap_or(7) as u8).collect()
    }

    /// RGB bytes of the pixels.
    pub fn rgb(&self) -> Vec<u8> {
        self.pixels.iter().flat_map(|c| [c.r(), c.g(), c.b()]).collect()
    }

    /// Writes the picture as a PNG file.
    pub fn save_png(&self, path: &Path) -> Result<()> {
        let file = create(path)?;
        let (width, height) = self.dimensions();
        encode_png(std::io::BufWriter::new(file), width, height, &self.rgb())
    }
}

/// Encodes RGB bytes, `width` × `height`, as a PNG into `out`.
fn encode_png(out: impl std::io::Write, width: u32, height: u32, rgb: &[u8]) -> Result<()> {
    let mut encoder = png::Encoder::new(out, width, height);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header()?;
    writer.write_image_data(rgb)?;
    writer.finish()?;
    Ok(())
}

/// Tiles in a row of an [`episode_strip`].
const STRIP_COLUMNS: usize = 4;

/// One episode of `seed` under `policy`, drawn as `learner render` draws its frames, as a PNG of `tiles` frames
/// spread evenly over the whole episode (the first and the last among them), each with a scene `side` pixels
/// square, in rows of 4. The episode's length is unknown until it ends, so frames are kept at a spacing that
/// doubles whenever twice `tiles` of them are held.
pub fn episode_strip(
    config: &ScenarioConfig,
    policy: &mut dyn Policy,
    name: &str,
    seed: u64,
    tiles: usize,
    side: u32,
) -> Result<Png> {
    let tiles = tiles.max(2);
    let mut episode = Episode::new(config, seed);
    policy.begin_episode(&episode, policy_seed(seed));
    let mut actions = vec![Action::Stay; episode.sensors().len()];
    let draw = |episode: &Episode| {
        let mut canvas = Canvas::new(side);
        canvas.draw_scene(episode);
        canvas.caption(&format!("{name} step {} {}/{}", episode.agent_step(), episode.captured(), episode.appeared()));
        canvas
    };
    let (mut kept, mut spacing) = (Vec::new(), 1u32);
    loop {
        let step = episode.agent_step();
        if episode.is_done() {
            kept.push(draw(&episode));
            break;
        }
        if step.is_multiple_of(spacing) {
            kept.push(draw(&episode));
            if kept.len() == 2 * tiles {
                // Every other frame goes: those left are `2 × spacing` apart.
                kept = kept.into_iter().step_by(2).collect();
                spacing *= 2;
            }
        }
        policy.act(&episode, &mut actions);
        episode.step(&actions);
    }
    // The last frame, and `tiles - 1` spread evenly over those before it.
    let last = kept.pop().expect("the last frame is kept");
    let (before, wanted) = (kept.len(), (tiles - 1).min(kept.len()));
    let picks: Vec<usize> = (0..wanted).map(|index| index * before / wanted).collect();
    let mut chosen: Vec<Canvas> =
        kept.into_iter().enumerate().filter(|(index, _)| picks.contains(index)).map(|(_, canvas)| canvas).collect();
    chosen.push(last);
    let (tile_width, tile_height) = chosen[0].dimensions();
    let columns = STRIP_COLUMNS.min(chosen.len());
    let rows = chosen.len().div_ceil(columns);
    let (width, height) = (tile_width as usize * columns, tile_height as usize * rows);
    let mut rgb = vec![255u8; width * height * 3];
    for (index, canvas) in chosen.iter().enumerate() {
        let (left, top) = ((index % columns) * tile_width as usize, (index / columns) * tile_height as usize);
        let tile = canvas.rgb();
        let row_bytes = tile_width as usize * 3;
        for y in 0..tile_height as usize {
            let at = ((top + y) * width + left) * 3;
            rgb[at..at + row_bytes].copy_from_slice(&tile[y * row_bytes..(y + 1) * row_bytes]);
        }
    }
    let mut bytes = Vec::new();
    encode_png(&mut bytes, width as u32, height as u32, &rgb)?;
    Ok(Png { bytes, width: width as u32, height: height as u32 })
}

/// An animated GIF being written, one canvas a frame.
pub struct GifWriter {
    encoder: gif::Encoder<std::io::BufWriter<std::fs::File>>,
    delay_cs: u16,
}

impl GifWriter {
    /// Creates `path` for frames of this size, shown `delay_cs` hundredths of a second each, looping.
    pub fn create(path: &Path, (width, height): (u32, u32), delay_cs: u16) -> Result<Self> {
        let file = create(path)?;
        let palette: Vec<u8> = PALETTE.iter().flat_map(|c| [c.r(), c.g(), c.b()]).collect();
        let mut encoder = gif::Encoder::new(std::io::BufWriter::new(file), width as u16, height as u16, &palette)?;
        encoder.set_repeat(gif::Repeat::Infinite)?;
        Ok(Self { encoder, delay_cs })
    }

    /// Appends one frame.
    pub fn push(&mut self, canvas: &Canvas) -> Result<()> {
        let (width, height) = canvas.dimensions();
        let mut frame = gif::Frame::from_indexed_pixels(width as u16, height as u16, canvas.indices(), None);
        frame.delay = self.delay_cs;
        self.encoder.write_frame(&frame)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_episode_strip_is_the_tiles_of_one_whole_episode() {
        let config = ScenarioConfig::default();
        let mut policy = vsn_common::policy::Baseline::Greedy.build();
        let png = episode_strip(&config, policy.as_mut(), "greedy", 3, 8, 64).unwrap();
        let tile = Canvas::new(64).dimensions();
        assert_eq!((png.width, png.height), (4 * tile.0, 2 * tile.1), "8 tiles in rows of 4");
        let decoded = png::Decoder::new(std::io::Cursor::new(&png.bytes)).read_info().unwrap();
        assert_eq!((decoded.info().width, decoded.info().height), (png.width, png.height));
    }
}
