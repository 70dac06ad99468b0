//! Pictures of the scene: an RGB canvas that embedded-graphics draws on (boxes, lines, a bitmap font, so no system
//! font is needed), encoded as GIF frames (a fixed palette) or PNG files.

use std::convert::Infallible;
use std::path::Path;

use anyhow::{Context, Result};
use embedded_graphics::mono_font::MonoTextStyle;
use embedded_graphics::mono_font::ascii::FONT_6X10;
use embedded_graphics::pixelcolor::Rgb888;
use embedded_graphics::prelude::*;
use embedded_graphics::primitives::{Line, PrimitiveStyle, PrimitiveStyleBuilder, Rectangle};
use embedded_graphics::text::{Baseline, Text};
use vsn_common::sim::{Aabb, Episode};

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
        let file = std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
        let (width, height) = self.dimensions();
        let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), width, height);
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        let mut writer = encoder.write_header()?;
        writer.write_image_data(&self.rgb())?;
        Ok(())
    }
}

/// An animated GIF being written, one canvas a frame.
pub struct GifWriter {
    encoder: gif::Encoder<std::io::BufWriter<std::fs::File>>,
    delay_cs: u16,
}

impl GifWriter {
    /// Creates `path` for frames of this size, shown `delay_cs` hundredths of a second each, looping.
    pub fn create(path: &Path, (width, height): (u32, u32), delay_cs: u16) -> Result<Self> {
        let file = std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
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
