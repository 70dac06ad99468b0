//! A scenario fitted to a site: the traffic statistics of tracks (a real tracker's output, or simulated episodes,
//! measured the same way), a scenario config written from them, and the table that checks one against the other.
//!
//! # What is measured
//! Every track is cut into windows of [`WINDOW`] ticks; a window whose two ends were seen gives a displacement,
//! hence a speed and a heading. A window is *moving* when its speed is above [`MOVING_SHARE`] of the median track
//! speed. From the windows come the speed spread, the heading and log-speed changes between consecutive moving
//! windows, stops and starts (moving → still and back) and reversals (a heading change above 150°). A track's first
//! box says where it entered: at a border of the site (within [`BORDER_MARGIN`] of it) or inside. Arrivals of one
//! entry zone no more than [`PLATOON_GAP`] ticks apart are one platoon. A track that ends before the last tick away
//! from the borders left inside the scene (a door, an occlusion the tracker did not bridge). A track that starts
//! at most [`SWITCH_GAP`] ticks after another ended, its first box's centre within the other's last box's width
//! of that box's centre, continues it under a new id (a tracker's id switch, or a lost track found again): the
//! pair is an id switch, neither an exit nor an arrival.
//!
//! # From statistics to a scenario
//! Spreads are fitted as uniform ranges of the same mean and standard deviation (mean ± √3·sd); rates per tick
//! from counts over exposure; a per-tick Gaussian walk's σ from the spread of window-to-window changes (a walk
//! averaged over windows of W ticks changes by σ²·(2W² + 1)/(3W) in variance from one window to the next; the
//! spread taken robustly, so that windows cut by a stop do not count as motion noise);
//! stop/start chances per tick from the per-window ones. Sensors are the base scenario's, scaled as a replay
//! scales them (views [`VIEW_TO_OBJECT`] times the median tracked side). A zone of fewer than [`FEW_ARRIVALS`]
//! arrivals is widened (its region by [`FEW_REGION_PAD`] along its border, its headings to at least ±15°).
//! Lights are not fitted: a cycle needs more frames than a site's file usually holds.

use std::f64::consts::{PI, TAU};

use crate::config::traffic::ZoneConfig;
use crate::config::{ScenarioConfig, Span};
use crate::replay::{Tracks, VIEW_TO_OBJECT};
use crate::sim::{Aabb, Action, Episode, SCENE_SIDE, ScriptedTrack};

/// Ticks a motion window spans.
pub const WINDOW: usize = 5;
/// A window moves when its speed is above this share of the median track speed.
pub const MOVING_SHARE: f64 = 0.3;
/// A track starting (or ending) with its box this close to a border of the site entered (or left) there, scene
/// units.
pub const BORDER_MARGIN: f64 = 0.06;
/// A track starting this many ticks after another's last, or fewer (and at least 1), where the other ended, is
/// the other under a new id.
pub const SWITCH_GAP: u64 = 2;
/// Arrivals of one zone this many ticks apart or fewer are one platoon.
pub const PLATOON_GAP: u64 = 3;
/// Tracks a zone needs for a speed range of its own.
const ZONE_OWN_SPEED: usize = 8;
/// Arrivals below which a zone's region and heading range are widened: a zone seen once or twice would otherwise
/// send every object along the one path seen, and a policy trained there would learn that path alone.
pub const FEW_ARRIVALS: usize = 5;
/// How far such a zone's region is widened each way, scene units.
pub const FEW_REGION_PAD: f64 = 0.1;
/// The least half-width of such a zone's heading range, radians (15°).
pub const FEW_HEADING_HALF: f64 = 0.26;

/// Where a track entered the site.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Entry {
    /// The border at the smallest x.
    West,
    /// The border at the largest x.
    East,
    /// The border at the smallest y.
    South,
    /// The border at the largest y.
    North,
    /// Away from every border.
    Inside,
}

impl Entry {
    /// Every entry, in table order.
    pub const ALL: [Entry; 5] = [Entry::West, Entry::East, Entry::South, Entry::North, Entry::Inside];

    /// The zone's name in a config.
    pub fn name(self) -> &'static str {
        match self {
            Entry::West => "west",
            Entry::East => "east",
            Entry::South => "south",
            Entry::North => "north",
            Entry::Inside => "inside",
        }
    }

    fn of(bbox: &Aabb, site: &Aabb) -> Entry {
        let gaps = [
            (bbox.x0 - site.x0, Entry::West),
            (site.x1 - bbox.x1, Entry::East),
            (bbox.y0 - site.y0, Entry::South),
            (site.y1 - bbox.y1, Entry::North),
        ];
        let (gap, side) = gaps.into_iter().min_by(|a, b| a.0.total_cmp(&b.0)).expect("four borders");
        if gap <= BORDER_MARGIN { side } else { Entry::Inside }
    }
}

/// What arrived through one entry.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ZoneStats {
    /// Objects that entered here (not counting those present at the start).
    pub arrivals: usize,
    /// Platoons they came in.
    pub platoons: usize,
    /// Ticks between members of a platoon.
    pub member_gaps: Vec<u64>,
    /// First box centres.
    pub starts: Vec<(f64, f64)>,
    /// Heading of each arrival's first moving window, radians.
    pub headings: Vec<f64>,
    /// Each arrival's median moving speed, scene units per tick.
    pub speeds: Vec<f64>,
}

/// The traffic statistics of a set of episodes' tracks.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SiteStats {
    /// Episodes (track files) measured.
    pub episodes: usize,
    /// Ticks, over all episodes.
    pub ticks: u64,
    /// Ticks at which an arrival could come (all but each episode's first).
    pub arrival_ticks: u64,
    /// Tracks in all.
    pub objects: usize,
    /// Tracks present at each episode's first tick.
    pub initial: usize,
    /// Ticks a track is present, summed over tracks.
    pub presence: u64,
    /// Per entry, in [`Entry::ALL`] order.
    pub zones: Vec<ZoneStats>,
    /// Each track's median width and height, scene units.
    pub sizes: Vec<(f64, f64)>,
    /// Each track's median moving speed.
    pub track_speeds: Vec<f64>,
    /// The speed of every moving window.
    pub window_speeds: Vec<f64>,
    /// Heading changes between consecutive moving windows, radians in (−π, π].
    pub heading_changes: Vec<f64>,
    /// Log speed changes between consecutive moving windows.
    pub log_speed_changes: Vec<f64>,
    /// Consecutive window pairs that started moving, and how many of them stopped.
    pub moving_pairs: usize,
    /// Of `moving_pairs`, those whose second window was still.
    pub stops: usize,
    /// Consecutive window pairs that started still.
    pub still_pairs: usize,
    /// Of `still_pairs`, those whose second window moved.
    pub starts: usize,
    /// Tracks that ended before their episode's last tick away from every border.
    pub inside_exits: usize,
    /// Ticks a track was seen away from every border: the exposure of `inside_exits` (an exit near a border
    /// cannot be told from a walk out of the frame, on real tracks or simulated ones).
    pub inside_presence: u64,
    /// Tracks continued by another under a new id (module docs); their exposure is `presence`.
    pub id_switches: usize,
}

/// Per track of `episode`: whether it ends in an id switch, and whether it starts from one (module docs). Each
/// ended track is paired with the nearest start that qualifies, in the order the tracks end.
fn id_switches(episode: &Tracks) -> (Vec<bool>, Vec<bool>) {
    let n = episode.tracks.len();
    let (mut ends, mut starts) = (vec![false; n], vec![false; n]);
    let last = |i: usize| {
        let boxes = &episode.tracks[i].boxes;
        boxes.iter().rev().flatten().next().map(|b| (episode.entry_ticks[i] + boxes.len() as u64 - 1, *b))
    };
    let first = |i: usize| episode.tracks[i].boxes.iter().flatten().next().map(|b| (episode.entry_ticks[i], *b));
    let mut order: Vec<usize> = (0..n).filter(|&i| last(i).is_some()).collect();
    order.sort_by_key(|&i| (last(i).map(|l| l.0), i));
    for i in order {
        let Some((end, ended)) = last(i) else { continue };
        if end + 1 >= episode.ticks {
            continue;
        }
        let (cx, cy) = ended.centre();
        let nearest = (0..n)
            .filter(|&j| j != i && !starts[j])
            .filter_map(|j| {
                let (start, started) = first(j)?;
                let (sx, sy) = started.centre();
                let distance = (sx - cx).hypot(sy - cy);
                (start > end && start - end <= SWITCH_GAP && distance <= ended.width()).then_some((distance, j))
            })
            .min_by(|a, b| a.0.total_cmp(&b.0));
        if let Some((_, j)) = nearest {
            ends[i] = true;
            starts[j] = true;
        }
    }
    (ends, starts)
}

fn wrap(angle: f64) -> f64 {
    let a = (angle + PI).rem_euclid(TAU) - PI;
    if a <= -PI { a + TAU } else { a }
}

fn median(values: &mut [f64]) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

/// Mean and standard deviation.
pub fn mean_sd(values: &[f64]) -> (f64, f64) {
    if values.is_empty() {
        return (0.0, 0.0);
    }
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
    (mean, var.sqrt())
}

/// Circular mean and circular standard deviation, `sqrt(−2 ln R)`.
fn circular(angles: &[f64]) -> (f64, f64) {
    if angles.is_empty() {
        return (0.0, PI);
    }
    let (s, c) = angles.iter().fold((0.0, 0.0), |(s, c), a| (s + a.sin(), c + a.cos()));
    let n = angles.len() as f64;
    let r = (s * s + c * c).sqrt() / n;
    (s.atan2(c), if r > 0.0 { (-2.0 * r.ln()).sqrt() } else { PI })
}

/// The tracks of one simulated episode, every object's box each tick from its appearance to its last tick, as
/// replayed tracks are (tick 0 is the scene before the first step). Sensors stay still: they never move objects.
pub fn simulated_tracks(config: &ScenarioConfig, seed: u64) -> Tracks {
    let mut episode = Episode::new(config, seed);
    let mut boxes: Vec<Vec<Option<Aabb>>> = vec![Vec::new(); episode.objects().len()];
    let mut entry: Vec<u64> = vec![0; episode.objects().len()];
    let record = |episode: &Episode, tick: u64, boxes: &mut Vec<Vec<Option<Aabb>>>, entry: &mut Vec<u64>| {
        for object in episode.present_objects() {
            let track = &mut boxes[object.id as usize];
            if track.is_empty() {
                entry[object.id as usize] = tick;
            }
            track.push(Some(object.bbox));
        }
    };
    record(&episode, 0, &mut boxes, &mut entry);
    let actions = vec![Action::Stay; episode.sensors().len()];
    while !episode.is_done() {
        episode.step_observed(&actions, |scene, report| record(scene, report.tick + 1, &mut boxes, &mut entry));
    }
    let ticks = episode.tick() + 1;
    let mut sides = Vec::new();
    let (mut entry_ticks, mut tracks) = (Vec::new(), Vec::new());
    for (track, tick) in boxes.into_iter().zip(entry) {
        if track.is_empty() {
            continue;
        }
        sides.extend(track.iter().flatten().map(|b| (b.width() + b.height()) / 2.0));
        entry_ticks.push(tick);
        tracks.push(ScriptedTrack { boxes: track });
    }
    let median_side = median(&mut sides);
    Tracks { entry_ticks, tracks, ticks, median_side }
}

struct Window {
    speed: f64,
    heading: f64,
}

fn windows(track: &ScriptedTrack) -> Vec<Option<Window>> {
    let centre = |k: usize| track.boxes.get(k).copied().flatten().map(|b| b.centre());
    (0..track.boxes.len().saturating_sub(WINDOW))
        .step_by(WINDOW)
        .map(|k| {
            let ((x0, y0), (x1, y1)) = (centre(k)?, centre(k + WINDOW)?);
            let (dx, dy) = ((x1 - x0) / WINDOW as f64, (y1 - y0) / WINDOW as f64);
            Some(Window { speed: dx.hypot(dy), heading: dy.atan2(dx) })
        })
        .collect()
}

impl SiteStats {
    /// Measures the tracks of one or more episodes on a site whose extent is `site` (the frame, in scene units).
    pub fn measure(episodes: &[Tracks], site: &Aabb) -> SiteStats {
        let mut stats = SiteStats { zones: vec![ZoneStats::default(); Entry::ALL.len()], ..SiteStats::default() };
        // The moving threshold: a share of the median track speed, over every episode.
        let mut all_speeds: Vec<f64> = episodes
            .iter()
            .flat_map(|e| &e.tracks)
            .filter_map(|t| {
                let mut speeds: Vec<f64> = windows(t).into_iter().flatten().map(|w| w.speed).collect();
                (!speeds.is_empty()).then(|| median(&mut speeds))
            })
            .collect();
        let threshold = MOVING_SHARE * median(&mut all_speeds);
        for episode in episodes {
            stats.episodes += 1;
            stats.ticks += episode.ticks;
            stats.arrival_ticks += episode.ticks.saturating_sub(1);
            let mut arrivals: Vec<(u64, Entry)> = Vec::new();
            let (switched_out, switched_in) = id_switches(episode);
            stats.id_switches += switched_out.iter().filter(|&&s| s).count();
            for (index, (track, &entry_tick)) in episode.tracks.iter().zip(&episode.entry_ticks).enumerate() {
                stats.objects += 1;
                let length = track.boxes.len() as u64;
                stats.presence += length;
                let seen: Vec<Aabb> = track.boxes.iter().flatten().copied().collect();
                stats.inside_presence += seen.iter().filter(|b| Entry::of(b, site) == Entry::Inside).count() as u64;
                let mut widths: Vec<f64> = seen.iter().map(Aabb::width).collect();
                let mut heights: Vec<f64> = seen.iter().map(Aabb::height).collect();
                stats.sizes.push((median(&mut widths), median(&mut heights)));
                let windows = windows(track);
                let mut moving_speeds: Vec<f64> =
                    windows.iter().flatten().filter(|w| w.speed > threshold).map(|w| w.speed).collect();
                stats.window_speeds.extend(&moving_speeds);
                let track_speed = (!moving_speeds.is_empty()).then(|| median(&mut moving_speeds));
                if let Some(speed) = track_speed {
                    stats.track_speeds.push(speed);
                }
                for pair in windows.windows(2) {
                    let (Some(a), Some(b)) = (&pair[0], &pair[1]) else { continue };
                    if a.speed > threshold {
                        stats.moving_pairs += 1;
                        if b.speed > threshold {
                            stats.heading_changes.push(wrap(b.heading - a.heading));
                            stats.log_speed_changes.push((b.speed / a.speed).ln());
                        } else {
                            stats.stops += 1;
                        }
                    } else {
                        stats.still_pairs += 1;
                        stats.starts += usize::from(b.speed > threshold);
                    }
                }
                if entry_tick + length < episode.ticks
                    && !switched_out[index]
                    && let Some(last) = seen.last()
                {
                    stats.inside_exits += usize::from(Entry::of(last, site) == Entry::Inside);
                }
                if entry_tick == 0 {
                    stats.initial += 1;
                    continue;
                }
                if switched_in[index] {
                    continue;
                }
                let entry = Entry::of(&seen[0], site);
                let zone = &mut stats.zones[entry as usize];
                zone.arrivals += 1;
                zone.starts.push(seen[0].centre());
                if let Some(w) = windows.iter().flatten().find(|w| w.speed > threshold) {
                    zone.headings.push(w.heading);
                }
                if let Some(speed) = track_speed {
                    zone.speeds.push(speed);
                }
                arrivals.push((entry_tick, entry));
            }
            arrivals.sort();
            for entry in Entry::ALL {
                let ticks: Vec<u64> = arrivals.iter().filter(|a| a.1 == entry).map(|a| a.0).collect();
                let zone = &mut stats.zones[entry as usize];
                for (index, &tick) in ticks.iter().enumerate() {
                    match index.checked_sub(1).map(|i| tick - ticks[i]) {
                        Some(gap) if gap <= PLATOON_GAP => zone.member_gaps.push(gap),
                        _ => zone.platoons += 1,
                    }
                }
            }
        }
        stats
    }

    /// The per-tick σ of a Gaussian walk whose window-to-window changes spread as `changes` do. The spread is
    /// the median absolute deviation's (× 1.4826, a Gaussian's σ): a window cut by a stop or a start changes its
    /// speed and heading by far more than the walk does, and would inflate a plain standard deviation.
    fn walk_sigma(changes: &[f64]) -> f64 {
        let w = WINDOW as f64;
        let mut values = changes.to_vec();
        let centre = median(&mut values);
        let mut deviations: Vec<f64> = changes.iter().map(|c| (c - centre).abs()).collect();
        1.4826 * median(&mut deviations) / ((2.0 * w * w + 1.0) / (3.0 * w)).sqrt()
    }

    /// A chance per tick from a chance per window.
    fn per_tick(events: usize, trials: usize) -> f64 {
        if trials == 0 {
            return 0.0;
        }
        let per_window = (events as f64 / trials as f64).min(1.0);
        1.0 - (1.0 - per_window).powf(1.0 / WINDOW as f64)
    }

    /// A scenario whose traffic has these statistics: sensors from `base` scaled to the tracked objects' size,
    /// episodes of the tracks' length, one tick a frame and a step, the site as the exit region, a zone an entry
    /// that saw an arrival.
    pub fn fit(&self, base: &ScenarioConfig, site: &Aabb, median_side: f64) -> ScenarioConfig {
        let mut config = base.clone();
        let fraction = |v: f64| (v / SCENE_SIDE).clamp(1e-4, 1.0);
        let uniform = |values: &[f64]| {
            let (mean, sd) = mean_sd(values);
            let half = 3f64.sqrt() * sd;
            Span::new(fraction(mean - half), fraction(mean + half))
        };
        let widths: Vec<f64> = self.sizes.iter().map(|s| s.0).collect();
        let heights: Vec<f64> = self.sizes.iter().map(|s| s.1).collect();
        let objects = &mut config.objects;
        objects.width = uniform(&widths);
        objects.height = uniform(&heights);
        objects.speed = uniform(&self.track_speeds);
        objects.stop_probability = Self::per_tick(self.stops, self.moving_pairs);
        objects.start_probability = Self::per_tick(self.starts, self.still_pairs);
        let reversals = self.heading_changes.iter().filter(|c| c.abs() > 5.0 * PI / 6.0).count();
        objects.reverse_probability = Self::per_tick(reversals, self.heading_changes.len());
        let turning: Vec<f64> = self.heading_changes.iter().copied().filter(|c| c.abs() <= 5.0 * PI / 6.0).collect();
        objects.max_turn_rate = 0.0;
        objects.turn_rate_jitter = 0.0;

        let traffic = &mut config.traffic;
        traffic.heading_noise = Self::walk_sigma(&turning);
        traffic.speed_noise = Self::walk_sigma(&self.log_speed_changes);
        traffic.exit_probability =
            if self.inside_presence > 0 { self.inside_exits as f64 / self.inside_presence as f64 } else { 0.0 };
        traffic.id_switch_probability =
            if self.presence > 0 { self.id_switches as f64 / self.presence as f64 } else { 0.0 };
        traffic.exit_region = Some([site.x0, site.y0, site.x1, site.y1]);
        let initial = (self.initial as f64 / self.episodes.max(1) as f64).round() as u32;
        traffic.initial = Span::fixed(initial);
        traffic.zones = Entry::ALL
            .iter()
            .zip(&self.zones)
            .filter(|(_, zone)| zone.arrivals > 0)
            .map(|(entry, zone)| {
                let xs = zone.starts.iter().map(|s| s.0);
                let ys = zone.starts.iter().map(|s| s.1);
                let clamp_x = |x: f64| x.clamp(site.x0, site.x1);
                let clamp_y = |y: f64| y.clamp(site.y0, site.y1);
                let few = zone.arrivals < FEW_ARRIVALS;
                // Along a border only: a border zone stays on its border.
                let (pad_x, pad_y) = match (few, entry) {
                    (false, _) => (0.0, 0.0),
                    (true, Entry::West | Entry::East) => (0.0, FEW_REGION_PAD),
                    (true, Entry::South | Entry::North) => (FEW_REGION_PAD, 0.0),
                    (true, Entry::Inside) => (FEW_REGION_PAD, FEW_REGION_PAD),
                };
                let region = [
                    clamp_x(xs.clone().fold(f64::INFINITY, f64::min) - pad_x),
                    clamp_y(ys.clone().fold(f64::INFINITY, f64::min) - pad_y),
                    clamp_x(xs.fold(f64::NEG_INFINITY, f64::max) + pad_x),
                    clamp_y(ys.fold(f64::NEG_INFINITY, f64::max) + pad_y),
                ];
                let mean_platoon = zone.arrivals as f64 / zone.platoons.max(1) as f64;
                let largest = (2.0 * mean_platoon - 1.0).round().max(1.0) as u32;
                let mut gaps: Vec<f64> = zone.member_gaps.iter().map(|&g| g as f64).collect();
                let (heading, spread) = circular(&zone.headings);
                let mut half = (3f64.sqrt() * spread).min(PI);
                if few {
                    half = half.max(FEW_HEADING_HALF);
                }
                ZoneConfig {
                    platoon: Span::new(1, largest),
                    platoon_gap: (median(&mut gaps).round() as u32).max(1),
                    heading: Span::new(heading - half, heading + half),
                    speed: (zone.speeds.len() >= ZONE_OWN_SPEED).then(|| uniform(&zone.speeds)),
                    ..ZoneConfig::new(
                        entry.name(),
                        region,
                        (zone.platoons as f64 / self.arrival_ticks.max(1) as f64).min(1.0),
                    )
                }
            })
            .collect();
        if traffic.zones.is_empty() {
            // No arrival at all: the objects present at the start are the whole traffic, drawn as a zone of rate
            // 0 covering the site.
            traffic.zones.push(ZoneConfig::new("site", [site.x0, site.y0, site.x1, site.y1], 0.0));
        }
        let ticks = (self.ticks / self.episodes.max(1) as u64).max(2);
        let steps = u32::try_from(ticks - 1).unwrap_or(u32::MAX);
        config.episode.agent_steps = Span::fixed(steps);
        config.episode.ticks_per_step = Span::fixed(1);

        let sensors = &mut config.sensors;
        let view_side =
            (sensors.view_width.min + sensors.view_width.max + sensors.view_height.min + sensors.view_height.max) / 4.0;
        let scale = VIEW_TO_OBJECT * median_side / (view_side * SCENE_SIDE);
        let scaled = |span: Span<f64>| Span::new((span.min * scale).min(1.0), (span.max * scale).min(1.0));
        sensors.view_width = scaled(sensors.view_width);
        sensors.view_height = scaled(sensors.view_height);
        sensors.speed = scaled(sensors.speed);
        config
    }

    /// The statistics as table rows: name, value.
    pub fn rows(&self) -> Vec<(String, f64)> {
        let episodes = self.episodes.max(1) as f64;
        let per_100 = |count: usize, exposure: u64| 100.0 * count as f64 / exposure.max(1) as f64;
        let mut rows = vec![
            ("objects an episode".to_owned(), self.objects as f64 / episodes),
            ("present at the start".to_owned(), self.initial as f64 / episodes),
            ("present at once (mean)".to_owned(), self.presence as f64 / self.ticks.max(1) as f64),
            ("ticks a track (mean)".to_owned(), self.presence as f64 / self.objects.max(1) as f64),
        ];
        for (entry, zone) in Entry::ALL.iter().zip(&self.zones) {
            if zone.arrivals == 0 {
                continue;
            }
            let name = entry.name();
            rows.push((format!("{name}: arrivals / 100 ticks"), per_100(zone.arrivals, self.arrival_ticks)));
            rows.push((format!("{name}: objects a platoon"), zone.arrivals as f64 / zone.platoons.max(1) as f64));
            let (heading, _) = circular(&zone.headings);
            rows.push((format!("{name}: arrival heading (°)"), heading.to_degrees()));
        }
        let (speed, speed_sd) = mean_sd(&self.window_speeds);
        let (_, heading_sd) = mean_sd(&self.heading_changes);
        let (_, log_speed_sd) = mean_sd(&self.log_speed_changes);
        let widths: Vec<f64> = self.sizes.iter().map(|s| s.0 / SCENE_SIDE).collect();
        let heights: Vec<f64> = self.sizes.iter().map(|s| s.1 / SCENE_SIDE).collect();
        rows.extend([
            ("speed, moving (side / 1000 ticks)".to_owned(), 1000.0 * speed / SCENE_SIDE),
            ("speed sd (side / 1000 ticks)".to_owned(), 1000.0 * speed_sd / SCENE_SIDE),
            ("heading change sd a window (°)".to_owned(), heading_sd.to_degrees()),
            ("log speed change sd a window".to_owned(), log_speed_sd),
            ("stops / 100 moving windows".to_owned(), per_100(self.stops, self.moving_pairs as u64)),
            ("starts / 100 still windows".to_owned(), per_100(self.starts, self.still_pairs as u64)),
            ("inside exits / 1000 ticks inside".to_owned(), 10.0 * per_100(self.inside_exits, self.inside_presence)),
            ("id switches / 1000 ticks".to_owned(), 10.0 * per_100(self.id_switches, self.presence)),
            ("width (side)".to_owned(), mean_sd(&widths).0),
            ("height (side)".to_owned(), mean_sd(&heights).0),
        ]);
        rows
    }
}

/// The site a frame of `width × height` pixels covers in scene units, as a replay maps it (longer side across
/// the scene, centred).
pub fn frame_site(width: f64, height: f64) -> Aabb {
    let scale = SCENE_SIDE / width.max(height);
    Aabb::centred(0.0, 0.0, width * scale, height * scale)
}

/// The check of a fitted scenario: each statistic of the tracks beside the same statistic of `episodes` simulated
/// episodes of `config` (seeds 0, 1, …), as a Markdown table.
pub fn check_table(tracks: &SiteStats, config: &ScenarioConfig, site: &Aabb, episodes: u64) -> String {
    let simulated: Vec<Tracks> = (0..episodes).map(|seed| simulated_tracks(config, seed)).collect();
    let simulated = SiteStats::measure(&simulated, site);
    let ours = simulated.rows();
    let mut out = format!("| statistic | tracks | simulated ({episodes} episodes) |\n| --- | --- | --- |\n");
    for (name, value) in tracks.rows() {
        let theirs = ours.iter().find(|(n, _)| *n == name).map_or_else(|| "—".to_owned(), |(_, v)| format!("{v:.3}"));
        out.push_str(&format!("| {name} | {value:.3} | {theirs} |\n"));
    }
    for (name, value) in &ours {
        if !tracks.rows().iter().any(|(n, _)| n == name) {
            out.push_str(&format!("| {name} | — | {value:.3} |\n"));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A site of two entry zones (one with platoons), smooth motion, stops, exits inside and id switches.
    const TRUTH: &str = r#"
[objects]
width = [0.03, 0.06]
height = [0.05, 0.09]
speed = [0.003, 0.006]
stop_probability = 0.01
start_probability = 0.05
reverse_probability = 0.0
max_turn_rate = 0.0
turn_rate_jitter = 0.0
[episode]
agent_steps = [300, 300]
ticks_per_step = [1, 1]
[traffic]
heading_noise = 0.03
speed_noise = 0.05
exit_probability = 0.003
id_switch_probability = 0.004
exit_region = [-1.0, -0.75, 1.0, 0.75]
initial = [3, 3]
[[traffic.zones]]
name = "west"
region = [-0.98, -0.5, -0.96, 0.5]
rate = 0.02
platoon = [1, 3]
platoon_gap = 2
heading = [-0.4, 0.4]
[[traffic.zones]]
name = "east"
region = [0.96, -0.6, 0.98, 0.2]
rate = 0.03
heading = [2.7, 3.5]
"#;

    fn close(name: &str, fitted: f64, truth: f64, relative: f64) {
        assert!(
            (fitted - truth).abs() <= relative * truth.abs(),
            "{name}: fitted {fitted}, truth {truth} (±{relative})"
        );
    }

    #[test]
    fn the_fitter_recovers_the_scenario_that_made_the_tracks() {
        let truth = ScenarioConfig::from_toml_str(TRUTH).unwrap();
        let site = Aabb { x0: -1.0, y0: -0.75, x1: 1.0, y1: 0.75 };
        let episodes: Vec<Tracks> = (0..300).map(|seed| simulated_tracks(&truth, seed)).collect();
        let stats = SiteStats::measure(&episodes, &site);
        let fitted = stats.fit(&ScenarioConfig::default(), &site, episodes[0].median_side);
        fitted.validate().unwrap();

        let names: Vec<&str> = fitted.traffic.zones.iter().map(|z| z.name.as_str()).collect();
        assert_eq!(names, ["west", "east"], "{:#?}", stats.zones);
        let (west, east) = (&fitted.traffic.zones[0], &fitted.traffic.zones[1]);
        // Platoons a zone, their sizes and gaps.
        close("west rate", west.rate, 0.02, 0.15);
        close("east rate", east.rate, 0.03, 0.15);
        assert_eq!((west.platoon, west.platoon_gap), (Span::new(1, 3), 2));
        assert_eq!(east.platoon, Span::fixed(1));
        // Arrival headings: the range's middle and width.
        let west_middle = (west.heading.min + west.heading.max) / 2.0;
        assert!(west_middle.abs() < 0.1, "west heading middle {west_middle} off 0");
        close("west heading width", west.heading.max - west.heading.min, 0.8, 0.25);
        let east_middle = wrap((east.heading.min + east.heading.max) / 2.0 - 3.1);
        assert!(east_middle.abs() < 0.1, "east heading middle {east_middle} off 3.1");
        // Where arrivals start.
        assert!(west.region[0] >= -1.0 && west.region[2] <= -0.94 && west.region[1] < -0.4 && west.region[3] > 0.4);
        // Motion, stops, exits, sizes, the objects present at the start.
        let (o, t) = (&fitted.objects, &fitted.traffic);
        close("speed min", o.speed.min, 0.003, 0.25);
        close("speed max", o.speed.max, 0.006, 0.15);
        close("heading noise", t.heading_noise, 0.03, 0.3);
        close("speed noise", t.speed_noise, 0.05, 0.4);
        close("stop probability", o.stop_probability, 0.01, 0.4);
        close("start probability", o.start_probability, 0.05, 0.4);
        close("exit probability", t.exit_probability, 0.003, 0.3);
        close("id switch probability", t.id_switch_probability, 0.004, 0.25);
        close("width min", o.width.min, 0.03, 0.1);
        close("width max", o.width.max, 0.06, 0.1);
        close("height min", o.height.min, 0.05, 0.1);
        close("height max", o.height.max, 0.09, 0.1);
        assert_eq!((t.initial, fitted.episode.agent_steps), (Span::fixed(3), Span::fixed(300)));
        assert_eq!(t.exit_region, Some([-1.0, -0.75, 1.0, 0.75]));

        // And the fitted scenario's own episodes measure as the tracks did.
        let again: Vec<Tracks> = (0..300).map(|seed| simulated_tracks(&fitted, 10_000 + seed)).collect();
        let again = SiteStats::measure(&again, &site).rows();
        for (name, value) in stats.rows() {
            let (_, simulated) = again.iter().find(|(n, _)| *n == name).unwrap_or_else(|| panic!("{name} missing"));
            let tolerance = if name.contains("heading (°)") { 6.0 } else { 0.2 * value.abs() + 0.02 };
            assert!((simulated - value).abs() <= tolerance, "{name}: tracks {value}, fitted simulation {simulated}");
        }
    }
}
