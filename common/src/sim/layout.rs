//! An episode's layout: every per-episode and per-entity value a scenario's spans leave open, drawn once from the
//! episode's seed.

use rand::RngExt;
use rand_pcg::Pcg64Mcg;

use crate::config::traffic::MAX_EPISODE_OBJECTS;
use crate::config::{ScenarioConfig, Span};

use super::*;

/// Everything that fixes an episode apart from the random draws of its dynamics.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeLayout {
    /// The sensors at the start.
    pub sensors: Vec<Sensor>,
    /// Every object the episode will see.
    pub objects: Vec<ObjectPlan>,
    /// Agent steps until the end.
    pub agent_steps: u32,
    /// Simulation ticks per agent step.
    pub ticks_per_step: u32,
    /// Capture rule.
    pub required_fraction: f64,
    /// Motion rules of the objects of class 0.
    pub dynamics: ObjectDynamics,
    /// Motion rules of each entry zone's objects: class `1 + i` is `zone_dynamics[i]`.
    pub zone_dynamics: Vec<ObjectDynamics>,
    /// Objects whose centre leaves this box are gone.
    pub exit_region: Aabb,
    /// Per object, the id switch that ends its track, if any (`traffic.id_switch_probability`); empty for none.
    /// A successor is an object of [`Self::objects`] that enters only by its predecessor's switch (its plan's
    /// `entry_tick` is [`SUCCESSOR_ENTRY`]).
    pub switches: Vec<Option<IdSwitch>>,
}

/// The end of a track by an id switch: after `after` ticks present the object leaves and `successor` takes its
/// place, with its box and motion.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct IdSwitch {
    /// Ticks the object is present before the switch (at least 1).
    pub after: u64,
    /// The id of the object that takes its place.
    pub successor: u32,
}

/// The entry tick of a successor's plan: it enters at its predecessor's switch, never on its own.
pub const SUCCESSOR_ENTRY: u64 = u64::MAX;

/// Each object's id switch for `traffic.id_switch_probability = probability`, drawn after the objects: a
/// geometric number of ticks present, and a successor appended where the switch can come before the episode's
/// last tick (successors switch in turn), until [`MAX_EPISODE_OBJECTS`]. Draws nothing at probability 0.
fn draw_switches(
    objects: &mut Vec<ObjectPlan>,
    probability: f64,
    total_ticks: u64,
    rng: &mut Pcg64Mcg,
) -> Vec<Option<IdSwitch>> {
    if probability <= 0.0 {
        return Vec::new();
    }
    // The earliest tick each object can be present from: its entry, or its predecessor's earliest switch.
    let mut earliest: Vec<u64> = objects.iter().map(|o| o.entry_tick).collect();
    let mut switches = Vec::with_capacity(objects.len());
    let mut index = 0;
    while index < objects.len() {
        // Ticks until the first success of a per-tick chance: 1 + ⌊ln U / ln(1 − p)⌋.
        let after = if probability >= 1.0 {
            1
        } else {
            let u: f64 = rng.random_range(f64::MIN_POSITIVE..1.0);
            1 + (u.ln() / (1.0 - probability).ln()).floor().min(total_ticks as f64) as u64
        };
        let switch_tick = earliest[index].saturating_add(after);
        if switch_tick < total_ticks && objects.len() < MAX_EPISODE_OBJECTS {
            let successor = u32::try_from(objects.len()).expect("fewer than 2^32 objects");
            objects.push(ObjectPlan { entry_tick: SUCCESSOR_ENTRY, ..objects[index] });
            earliest.push(switch_tick);
            switches.push(Some(IdSwitch { after, successor }));
        } else {
            switches.push(None);
        }
        index += 1;
    }
    switches
}

pub(super) fn draw_span_f64(rng: &mut Pcg64Mcg, span: Span<f64>) -> f64 {
    if span.min == span.max { span.min } else { rng.random_range(span.min..=span.max) }
}

pub(super) fn draw_span_u32(rng: &mut Pcg64Mcg, span: Span<u32>) -> u32 {
    rng.random_range(span.min..=span.max)
}

/// A uniform point for the centre of a box of this size, so that the box lies in the scene.
pub(super) fn draw_centre(rng: &mut Pcg64Mcg, extent: f64) -> f64 {
    let room = SCENE_HALF - extent / 2.0;
    if room <= 0.0 { 0.0 } else { rng.random_range(-room..=room) }
}

/// Draws every per-episode and per-entity value of the config.
pub fn draw_layout(config: &ScenarioConfig, rng: &mut Pcg64Mcg) -> EpisodeLayout {
    use std::f64::consts::{FRAC_PI_2, FRAC_PI_3, PI, TAU};
    let agent_steps = draw_span_u32(rng, config.episode.agent_steps);
    let ticks_per_step = draw_span_u32(rng, config.episode.ticks_per_step);
    let total_ticks = u64::from(agent_steps) * u64::from(ticks_per_step);

    let sensor_count = draw_span_u32(rng, config.sensors.count);
    let sensors = (0..sensor_count)
        .map(|_| {
            let width = draw_span_f64(rng, config.sensors.view_width) * SCENE_SIDE;
            let height = draw_span_f64(rng, config.sensors.view_height) * SCENE_SIDE;
            let speed = draw_span_f64(rng, config.sensors.speed) * SCENE_SIDE;
            let cx = draw_centre(rng, width);
            let cy = draw_centre(rng, height);
            Sensor { view: Aabb::centred(cx, cy, width, height), speed }
        })
        .collect();

    let rules = &config.objects;
    let dynamics = ObjectDynamics {
        stop_probability: rules.stop_probability,
        start_probability: rules.start_probability,
        reverse_probability: rules.reverse_probability,
        max_turn_rate: rules.max_turn_rate,
        turn_rate_jitter: rules.turn_rate_jitter,
        heading_noise: config.traffic.heading_noise,
        speed_noise: config.traffic.speed_noise,
        speed_range: (rules.speed.min * SCENE_SIDE, rules.speed.max * SCENE_SIDE),
        exit_probability: config.traffic.exit_probability,
    };
    if !config.traffic.zones.is_empty() {
        let mut layout = draw_zoned(config, rng, sensors, agent_steps, ticks_per_step, dynamics);
        layout.switches = draw_switches(&mut layout.objects, config.traffic.id_switch_probability, total_ticks, rng);
        return layout;
    }
    let object_count = draw_span_u32(rng, rules.count);
    let initial_share = draw_span_f64(rng, rules.initial_fraction);
    let initial = ((f64::from(object_count) * initial_share).round() as u32).clamp(1, object_count);
    let moving_share = dynamics.moving_share();
    let mut objects: Vec<ObjectPlan> = (0..object_count)
        .map(|index| {
            let width = draw_span_f64(rng, rules.width) * SCENE_SIDE;
            let height = draw_span_f64(rng, rules.height) * SCENE_SIDE;
            let speed = draw_span_f64(rng, rules.speed) * SCENE_SIDE;
            if index < initial {
                let cx = draw_centre(rng, width);
                let cy = draw_centre(rng, height);
                ObjectPlan {
                    bbox: Aabb::centred(cx, cy, width, height),
                    entry_tick: 0,
                    heading: rng.random_range(0.0..TAU),
                    speed,
                    moving: rng.random_bool(moving_share),
                    class: 0,
                }
            } else {
                // Enters touching one border from inside, heading into the scene within ±60° of the normal.
                let entry_tick = rng.random_range(1..total_ticks.max(2));
                let side = rng.random_range(0..4u8);
                let along_x = draw_centre(rng, width);
                let along_y = draw_centre(rng, height);
                let (cx, cy, inward) = match side {
                    0 => (-SCENE_HALF + width / 2.0, along_y, 0.0),
                    1 => (SCENE_HALF - width / 2.0, along_y, PI),
                    2 => (along_x, -SCENE_HALF + height / 2.0, FRAC_PI_2),
                    _ => (along_x, SCENE_HALF - height / 2.0, -FRAC_PI_2),
                };
                ObjectPlan {
                    bbox: Aabb::centred(cx, cy, width, height),
                    entry_tick,
                    heading: inward + rng.random_range(-FRAC_PI_3..=FRAC_PI_3),
                    speed,
                    moving: true,
                    class: 0,
                }
            }
        })
        .collect();
    let switches = draw_switches(&mut objects, config.traffic.id_switch_probability, total_ticks, rng);

    EpisodeLayout {
        sensors,
        objects,
        agent_steps,
        ticks_per_step,
        required_fraction: config.capture.required_fraction,
        dynamics,
        zone_dynamics: Vec::new(),
        exit_region: Aabb::scene(),
        switches,
    }
}

/// A uniform point in `[low, high]`, no draw when the range is one point.
fn draw_between(rng: &mut Pcg64Mcg, low: f64, high: f64) -> f64 {
    if low >= high { low } else { rng.random_range(low..=high) }
}

/// The objects of a scenario with entry zones: `traffic.initial` objects with their whole box in the exit region
/// (where it fits), each of a
/// zone drawn by the zones' rates, then each zone's platoons, a tick at a time (a platoon that would set off in
/// its light's red sets off at the next green), until the episode's last tick or [`MAX_EPISODE_OBJECTS`].
fn draw_zoned(
    config: &ScenarioConfig,
    rng: &mut Pcg64Mcg,
    sensors: Vec<Sensor>,
    agent_steps: u32,
    ticks_per_step: u32,
    dynamics: ObjectDynamics,
) -> EpisodeLayout {
    let traffic = &config.traffic;
    let rules = &config.objects;
    let total_ticks = u64::from(agent_steps) * u64::from(ticks_per_step);
    let [ex0, ey0, ex1, ey1] = traffic.exit_box();
    let zone_dynamics: Vec<ObjectDynamics> = traffic
        .zones
        .iter()
        .map(|zone| {
            let speed = zone.speed.unwrap_or(rules.speed);
            ObjectDynamics {
                stop_probability: zone.stop_probability.unwrap_or(dynamics.stop_probability),
                start_probability: zone.start_probability.unwrap_or(dynamics.start_probability),
                reverse_probability: zone.reverse_probability.unwrap_or(dynamics.reverse_probability),
                heading_noise: zone.heading_noise.unwrap_or(dynamics.heading_noise),
                speed_noise: zone.speed_noise.unwrap_or(dynamics.speed_noise),
                speed_range: (speed.min * SCENE_SIDE, speed.max * SCENE_SIDE),
                exit_probability: zone.exit_probability.unwrap_or(dynamics.exit_probability),
                ..dynamics
            }
        })
        .collect();
    let size = |rng: &mut Pcg64Mcg| {
        (draw_span_f64(rng, rules.width) * SCENE_SIDE, draw_span_f64(rng, rules.height) * SCENE_SIDE)
    };
    let arrival = |rng: &mut Pcg64Mcg, zone: usize, centre: (f64, f64), entry_tick: u64, moving: bool| {
        let config = &traffic.zones[zone];
        let (width, height) = size(rng);
        let speed = draw_span_f64(rng, config.speed.unwrap_or(rules.speed)) * SCENE_SIDE;
        ObjectPlan {
            bbox: Aabb::centred(centre.0, centre.1, width, height),
            entry_tick,
            heading: draw_span_f64(rng, config.heading),
            speed,
            moving,
            class: u16::try_from(zone + 1).expect("fewer than 65535 zones"),
        }
    };
    let total_rate: f64 = traffic.zones.iter().map(|z| z.rate).sum();
    let initial = draw_span_u32(rng, traffic.initial) as usize;
    let mut objects = Vec::with_capacity(initial);
    for _ in 0..initial.min(MAX_EPISODE_OBJECTS) {
        let zone = if total_rate > 0.0 {
            let mut pick = rng.random_range(0.0..total_rate);
            traffic.zones.iter().position(|z| {
                pick -= z.rate;
                pick < 0.0
            })
        } else {
            None
        }
        .unwrap_or_else(|| rng.random_range(0..traffic.zones.len()));
        let moving = rng.random_bool(zone_dynamics[zone].moving_share());
        let mut object = arrival(rng, zone, (0.0, 0.0), 0, moving);
        // The whole box in the exit region where it fits, as a tracker's boxes lie in its frame.
        let (half_w, half_h) = (object.bbox.width() / 2.0, object.bbox.height() / 2.0);
        let (cx, cy) = (
            draw_between(rng, (ex0 + half_w).min(ex1 - half_w), (ex1 - half_w).max(ex0 + half_w)),
            draw_between(rng, (ey0 + half_h).min(ey1 - half_h), (ey1 - half_h).max(ey0 + half_h)),
        );
        object.bbox = object.bbox.translated(cx, cy);
        objects.push(object);
    }
    'zones: for (index, zone) in traffic.zones.iter().enumerate() {
        let [x0, y0, x1, y1] = zone.region;
        for tick in 1..total_ticks {
            if !rng.random_bool(zone.rate) {
                continue;
            }
            let sets_off = zone.light.map_or(tick, |light| light.next_green(tick));
            let members = draw_span_u32(rng, zone.platoon);
            for member in 0..u64::from(members) {
                let entry_tick = sets_off + member * u64::from(zone.platoon_gap);
                if entry_tick >= total_ticks {
                    break;
                }
                if objects.len() >= MAX_EPISODE_OBJECTS {
                    break 'zones;
                }
                let centre = (draw_between(rng, x0, x1), draw_between(rng, y0, y1));
                objects.push(arrival(rng, index, centre, entry_tick, true));
            }
        }
    }
    EpisodeLayout {
        sensors,
        objects,
        agent_steps,
        ticks_per_step,
        required_fraction: config.capture.required_fraction,
        dynamics,
        zone_dynamics,
        exit_region: Aabb { x0: ex0, y0: ey0, x1: ex1, y1: ey1 },
        switches: Vec::new(),
    }
}
