//! An episode's layout: every per-episode and per-entity value a scenario's spans leave open, drawn once from the
//! episode's seed.

use rand::RngExt;
use rand_pcg::Pcg64Mcg;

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
    /// Motion rules.
    pub dynamics: ObjectDynamics,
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
    let object_count = draw_span_u32(rng, rules.count);
    let initial_share = draw_span_f64(rng, rules.initial_fraction);
    let initial = ((f64::from(object_count) * initial_share).round() as u32).clamp(1, object_count);
    let moving_share = if rules.start_probability + rules.stop_probability > 0.0 {
        rules.start_probability / (rules.start_probability + rules.stop_probability)
    } else {
        1.0
    };
    let objects = (0..object_count)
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
                }
            }
        })
        .collect();

    EpisodeLayout {
        sensors,
        objects,
        agent_steps,
        ticks_per_step,
        required_fraction: config.capture.required_fraction,
        dynamics: ObjectDynamics {
            stop_probability: rules.stop_probability,
            start_probability: rules.start_probability,
            reverse_probability: rules.reverse_probability,
            max_turn_rate: rules.max_turn_rate,
            turn_rate_jitter: rules.turn_rate_jitter,
        },
    }
}
