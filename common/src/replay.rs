//! Real tracker output as the overview camera (the paper's section 5, Fig. 5): a MOTChallenge file
//! (`frame,id,x,y,w,h,conf,…`, pixels, frames from 1) becomes the objects of an episode, and simulated sensors
//! chase them.
//!
//! # From frame pixels to scene units
//! The frame is scaled uniformly (aspect kept) so that its longer side spans the scene's 2 units, centred: a
//! 640×480 frame covers x ∈ [−1, 1], y ∈ [−0.75, 0.75], with y up (pixel rows grow downwards). One frame is one
//! simulation tick.
//!
//! # What real tracker output does
//! - Blank lines and `#` comments are skipped; lines may come in any order (they are sorted by frame).
//! - A frame where an id is missing (a missed detection) keeps the object at its last box.
//! - An id unseen for more than `max_gap` frames has ended: if it comes back, it is a new object.
//! - Boxes are clipped to the frame; one wholly outside counts as a missed detection.
//! - A malformed line is an error naming the line.
//!
//! # Sensor views
//! Sensors are drawn from the scenario config as in training, then their view sizes and speeds are scaled so that
//! the mean view side is [`VIEW_TO_OBJECT`] times the median tracked box side (the mean of its width and height:
//! pedestrians are taller than wide), or by a factor given by hand.

use std::collections::BTreeMap;

use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;

use crate::config::ScenarioConfig;
use crate::sim::{Aabb, Episode, EpisodeLayout, ObjectDynamics, ObjectPlan, SCENE_SIDE, ScriptedTrack, draw_layout};

/// One detection of a tracker output line.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detection {
    /// Frame number, from 1.
    pub frame: u32,
    /// Track id.
    pub id: i64,
    /// Left edge, pixels.
    pub x: f64,
    /// Top edge, pixels.
    pub y: f64,
    /// Width, pixels.
    pub width: f64,
    /// Height, pixels.
    pub height: f64,
}

/// What is wrong with tracker input.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ReplayError {
    /// A line that is not `frame,id,x,y,w,h,…`.
    #[error("line {line}: {reason}: {text:?}")]
    Malformed {
        /// Line number, from 1.
        line: usize,
        /// What is wrong.
        reason: String,
        /// The line.
        text: String,
    },
    /// No detection at all.
    #[error("the tracker output holds no detection")]
    Empty,
    /// Frames spanning more than a replay takes.
    #[error("frames {first} to {last} span more than {MAX_REPLAY_FRAMES} frames")]
    TooLong {
        /// The first frame.
        first: u32,
        /// The last frame.
        last: u32,
    },
    /// A largest gap beyond [`MAX_GAP`].
    #[error("a gap of {0} frames is more than the {MAX_GAP} a track may have")]
    Gap(u32),
    /// A frame size that is not positive.
    #[error("frame size {0}×{1} is not positive")]
    FrameSize(f64, f64),
}

/// Frames one replay may span: about 9 hours at 30 frames a second. A replay steps through every frame, so a file
/// whose frame numbers span more would run for days.
pub const MAX_REPLAY_FRAMES: u32 = 1_000_000;

/// The largest gap (frames an id goes unseen) a track may bridge; a track holds a slot for every frame.
pub const MAX_GAP: u32 = 1_000;

/// Parses MOTChallenge lines `frame,id,x,y,w,h[,conf,…]`.
pub fn parse_mot(text: &str) -> Result<Vec<Detection>, ReplayError> {
    let mut detections = Vec::new();
    for (index, raw) in text.lines().enumerate() {
        let line = raw.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let malformed = |reason: String| ReplayError::Malformed { line: index + 1, reason, text: raw.to_owned() };
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        if fields.len() < 6 {
            return Err(malformed(format!("{} fields, need at least 6 (frame,id,x,y,w,h)", fields.len())));
        }
        let number = |i: usize, name: &str| {
            fields[i]
                .parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| malformed(format!("{name} {:?} is not a number", fields[i])))
        };
        let frame = number(0, "frame")?;
        if frame < 1.0 || frame.fract() != 0.0 || frame > f64::from(u32::MAX) {
            return Err(malformed(format!("frame {frame} is not a whole number from 1")));
        }
        let id = number(1, "id")?;
        if id < 0.0 || id.fract() != 0.0 {
            return Err(malformed(format!("id {id} is not a track id (whole, not negative)")));
        }
        let (x, y, width, height) = (number(2, "x")?, number(3, "y")?, number(4, "width")?, number(5, "height")?);
        if width <= 0.0 || height <= 0.0 {
            return Err(malformed(format!("box {width}×{height} is empty")));
        }
        detections.push(Detection { frame: frame as u32, id: id as i64, x, y, width, height });
    }
    if detections.is_empty() {
        return Err(ReplayError::Empty);
    }
    Ok(detections)
}

/// Tracked objects in scene units, ready to become an episode.
#[derive(Debug, Clone, PartialEq)]
pub struct Tracks {
    /// Entry tick of each object (frame − first frame).
    pub entry_ticks: Vec<u64>,
    /// Boxes of each object from its entry.
    pub tracks: Vec<ScriptedTrack>,
    /// Ticks from the first frame to the last, inclusive.
    pub ticks: u64,
    /// Median box side (mean of width and height), scene units.
    pub median_side: f64,
}

/// Turns detections into tracks: clipped to the frame, mapped to scene units, split where an id is unseen for
/// more than `max_gap` frames.
pub fn build_tracks(
    detections: &[Detection],
    frame_width: f64,
    frame_height: f64,
    max_gap: u32,
) -> Result<Tracks, ReplayError> {
    if !(frame_width > 0.0 && frame_height > 0.0) {
        return Err(ReplayError::FrameSize(frame_width, frame_height));
    }
    let scale = SCENE_SIDE / frame_width.max(frame_height);
    let to_scene = |d: &Detection| -> Option<Aabb> {
        let (x0, y0) = (d.x.max(0.0), d.y.max(0.0));
        let (x1, y1) = ((d.x + d.width).min(frame_width), (d.y + d.height).min(frame_height));
        (x1 > x0 && y1 > y0).then(|| Aabb {
            x0: (x0 - frame_width / 2.0) * scale,
            x1: (x1 - frame_width / 2.0) * scale,
            y0: (frame_height / 2.0 - y1) * scale,
            y1: (frame_height / 2.0 - y0) * scale,
        })
    };
    if max_gap > MAX_GAP {
        return Err(ReplayError::Gap(max_gap));
    }
    let first = detections.iter().map(|d| d.frame).min().ok_or(ReplayError::Empty)?;
    let last = detections.iter().map(|d| d.frame).max().ok_or(ReplayError::Empty)?;
    if last - first >= MAX_REPLAY_FRAMES {
        return Err(ReplayError::TooLong { first, last });
    }
    // Per id, its boxes by frame (sorted; a duplicate frame keeps the later line).
    let mut by_id: BTreeMap<i64, BTreeMap<u32, Option<Aabb>>> = BTreeMap::new();
    for d in detections {
        by_id.entry(d.id).or_default().insert(d.frame, to_scene(d));
    }
    let mut segments: Vec<(u32, Vec<Option<Aabb>>)> = Vec::new();
    for frames in by_id.values() {
        let mut current: Option<(u32, u32, Vec<Option<Aabb>>)> = None; // (start, last seen, boxes)
        for (&frame, &bbox) in frames {
            match &mut current {
                Some((_, seen, boxes)) if frame - *seen <= max_gap + 1 => {
                    boxes.extend(std::iter::repeat_n(None, (frame - *seen - 1) as usize));
                    boxes.push(bbox);
                    *seen = frame;
                }
                _ => {
                    if let Some((start, _, boxes)) = current.take() {
                        segments.push((start, boxes));
                    }
                    current = Some((frame, frame, vec![bbox]));
                }
            }
        }
        if let Some((start, _, boxes)) = current {
            segments.push((start, boxes));
        }
    }
    // A track must start with a box inside the frame: drop leading misses (and tracks never inside).
    let mut entry_ticks = Vec::new();
    let mut tracks = Vec::new();
    let mut sides = Vec::new();
    for (start, boxes) in segments {
        let Some(lead) = boxes.iter().position(Option::is_some) else { continue };
        let boxes: Vec<Option<Aabb>> = boxes[lead..].to_vec();
        sides.extend(boxes.iter().flatten().map(|b| (b.width() + b.height()) / 2.0));
        entry_ticks.push(u64::from(start - first) + lead as u64);
        tracks.push(ScriptedTrack { boxes });
    }
    if tracks.is_empty() {
        return Err(ReplayError::Empty);
    }
    sides.sort_by(f64::total_cmp);
    let median_side = sides[sides.len() / 2];
    Ok(Tracks { entry_ticks, tracks, ticks: u64::from(last - first) + 1, median_side })
}

/// Mean view side over median tracked side, by default. Training views are about 4 times a vehicle's side, but
/// tracked pedestrians are large in their frame (TUD-Campus: 130 px of 480): at 4 times, one view would cover most
/// of the scene and every policy would capture everything. Twice the side still frames one person with room.
pub const VIEW_TO_OBJECT: f64 = 2.0;

/// How tracked objects become episodes.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplaySettings {
    /// Sensors (count, view sizes, speeds) are drawn from this config's ranges.
    pub scenario: ScenarioConfig,
    /// Frames (ticks) per agent step.
    pub ticks_per_step: u32,
    /// Factor for view sizes and sensor speeds; [`Tracks::view_scale`] when `None`.
    pub view_scale: Option<f64>,
}

impl Tracks {
    /// The factor that view sizes and sensor speeds get by default: mean view side = [`VIEW_TO_OBJECT`] × the
    /// median tracked side.
    pub fn view_scale(&self, scenario: &ScenarioConfig) -> f64 {
        let sensors = &scenario.sensors;
        let view_side =
            (sensors.view_width.min + sensors.view_width.max + sensors.view_height.min + sensors.view_height.max) / 4.0;
        VIEW_TO_OBJECT * self.median_side / (view_side * SCENE_SIDE)
    }

    /// The episode of these tracks with sensors drawn from `settings` with `seed`.
    pub fn episode(&self, settings: &ReplaySettings, seed: u64) -> Episode {
        let mut rng = Pcg64Mcg::seed_from_u64(seed);
        let drawn = draw_layout(&settings.scenario, &mut rng);
        let scale = settings.view_scale.unwrap_or_else(|| self.view_scale(&settings.scenario));
        let sensors = drawn
            .sensors
            .into_iter()
            .map(|mut sensor| {
                let (cx, cy) = sensor.view.centre();
                let (w, h) =
                    ((sensor.view.width() * scale).min(SCENE_SIDE), (sensor.view.height() * scale).min(SCENE_SIDE));
                sensor.view = Aabb::centred(cx, cy, w, h);
                sensor.apply(crate::sim::Action::Stay); // clamps the scaled view into the scene
                sensor.speed *= scale;
                sensor
            })
            .collect();
        let objects = self
            .tracks
            .iter()
            .zip(&self.entry_ticks)
            .map(|(track, &entry_tick)| ObjectPlan {
                bbox: track.boxes[0].expect("tracks start with a box"),
                entry_tick,
                heading: 0.0,
                speed: 0.0,
                moving: false,
                class: 0,
            })
            .collect();
        let ticks_per_step = settings.ticks_per_step.max(1);
        let agent_steps = u32::try_from(self.ticks.div_ceil(u64::from(ticks_per_step))).unwrap_or(u32::MAX);
        let layout = EpisodeLayout {
            sensors,
            objects,
            agent_steps,
            ticks_per_step,
            required_fraction: settings.scenario.capture.required_fraction,
            dynamics: ObjectDynamics::FROZEN,
            zone_dynamics: Vec::new(),
            exit_region: Aabb::scene(),
            switches: Vec::new(),
        };
        Episode::from_tracks(layout, self.tracks.clone(), seed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn real_tracker_quirks_are_handled_and_bad_lines_named() {
        let text = "\n# a comment\n3,1,100,100,20,40,1,-1,-1,-1\n1,1,90,100,20,40,1,-1,-1,-1\n\n\
                    1,2,630,470,40,40,0.5\n2,2,700,700,10,10,0.5\n40,1,10,10,20,40,1\n";
        let detections = parse_mot(text).unwrap();
        assert_eq!(detections.len(), 5);
        let tracks = build_tracks(&detections, 640.0, 480.0, 10).unwrap();
        // id 1: frames 1 and 3 (frame 2 missed, box held), then back at 40 after a 36-frame gap: a new object.
        // id 2: clipped at the frame corner, then wholly outside (a miss).
        assert_eq!(tracks.tracks.len(), 3, "{tracks:?}");
        assert_eq!(tracks.ticks, 40);
        let first = &tracks.tracks[0].boxes;
        assert_eq!(first.len(), 3);
        assert!(first[0].is_some() && first[1].is_none() && first[2].is_some());
        assert_eq!(tracks.entry_ticks, vec![0, 39, 0]);
        let corner = tracks.tracks[2].boxes[0].unwrap();
        assert!(corner.x1 <= 1.0 + 1e-12 && corner.y0 >= -0.75 - 1e-12, "{corner:?}");

        for (bad, expected) in [
            ("1,2,3", "line 1: 3 fields"),
            ("\n\n0,1,1,1,1,1", "line 3: frame 0"),
            ("1,-1,1,1,1,1", "id -1"),
            ("1,1,x,1,1,1", "x \"x\" is not a number"),
            ("1,1,1,1,0,1", "is empty"),
        ] {
            let error = parse_mot(bad).unwrap_err().to_string();
            assert!(error.contains(expected), "{bad:?}: {error}");
        }
        assert_eq!(parse_mot("\n\n"), Err(ReplayError::Empty));
    }

    #[test]
    fn a_replay_of_days_of_frames_or_an_unbounded_gap_is_refused_before_anything_is_allocated() {
        // Two lines: frame numbers a file may well hold by mistake; stepping through them would take days, and
        // a gap this long bridged would be gigabytes of empty slots.
        let detections = parse_mot("1,1,10,10,20,20\n4000000000,1,10,10,20,20\n").unwrap();
        let long = build_tracks(&detections, 640.0, 480.0, 10).unwrap_err();
        assert_eq!(long, ReplayError::TooLong { first: 1, last: 4_000_000_000 });
        assert!(long.to_string().contains("span more than 1000000 frames"), "{long}");
        let near = parse_mot("1,1,10,10,20,20\n900,1,10,10,20,20\n").unwrap();
        assert_eq!(build_tracks(&near, 640.0, 480.0, MAX_GAP + 1).unwrap_err(), ReplayError::Gap(MAX_GAP + 1));
        let bridged = build_tracks(&near, 640.0, 480.0, MAX_GAP).unwrap();
        assert_eq!((bridged.tracks.len(), bridged.tracks[0].boxes.len()), (1, 900), "a gap up to the limit is bridged");
    }

    #[test]
    fn replayed_objects_follow_their_tracks_and_leave_after_the_last_box() {
        let text = "1,1,300,220,40,40\n2,1,310,220,40,40\n3,1,320,220,40,40\n1,2,0,0,40,40\n";
        let tracks = build_tracks(&parse_mot(text).unwrap(), 640.0, 480.0, 5).unwrap();
        let settings = ReplaySettings { scenario: ScenarioConfig::default(), ticks_per_step: 1, view_scale: None };
        let mut episode = tracks.episode(&settings, 1);
        assert_eq!(episode.appeared(), 2);
        let actions = vec![crate::sim::Action::Stay; episode.sensors().len()];
        let x_of = |e: &Episode, id: u32| e.objects()[id as usize].bbox.centre().0;
        let start = x_of(&episode, 0);
        episode.step(&actions);
        // Object 1 ends after frame 1; object 0 moved 10 px right, in scene units 10 · 2/640.
        assert!(episode.present_ids().len() <= 2);
        episode.step(&actions);
        let moved = x_of(&episode, 0) - start;
        assert!((moved - 20.0 * 2.0 / 640.0).abs() < 1e-9, "{moved}");
        assert!(!episode.objects()[1].is_visible() || episode.objects()[1].captured);
        // 40 px boxes: 0.125 units a side; views of twice that against the training mean of 0.3.
        assert!((tracks.view_scale(&settings.scenario) - 2.0 * 0.125 / 0.3).abs() < 1e-9);
    }
}
