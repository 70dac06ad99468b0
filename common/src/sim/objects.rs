//! The objects (vehicles): their phases, dynamics and plans, a scripted track for replayed ones, and one tick of
//! motion, whose draws depend on the object's own state only.

use rand::RngExt;
use rand_distr::StandardNormal;
use rand_pcg::Pcg64Mcg;

use super::*;

/// Where an object is in its life.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ObjectPhase {
    /// Not yet entered.
    Pending,
    /// In the scene.
    Present,
    /// Gone for good across a border.
    Left,
}

/// The motion rules shared by every object of an episode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObjectDynamics {
    /// Chance per tick that a moving object stops.
    pub stop_probability: f64,
    /// Chance per tick that a stationary object starts.
    pub start_probability: f64,
    /// Chance per tick that a moving object reverses.
    pub reverse_probability: f64,
    /// Largest turn rate, radians per tick.
    pub max_turn_rate: f64,
    /// Largest change of the turn rate per tick.
    pub turn_rate_jitter: f64,
    /// Standard deviation of the heading's Gaussian change per tick while moving; 0 draws nothing.
    pub heading_noise: f64,
    /// Standard deviation of the log speed's Gaussian change per tick while moving; 0 draws nothing.
    pub speed_noise: f64,
    /// The speeds a changing speed stays within, scene units per tick.
    pub speed_range: (f64, f64),
    /// Chance per tick that a present object leaves where it is; 0 draws nothing.
    pub exit_probability: f64,
}

impl ObjectDynamics {
    /// Objects that never move: useful for hand-made scenes.
    pub const FROZEN: ObjectDynamics = ObjectDynamics {
        stop_probability: 0.0,
        start_probability: 0.0,
        reverse_probability: 0.0,
        max_turn_rate: 0.0,
        turn_rate_jitter: 0.0,
        heading_noise: 0.0,
        speed_noise: 0.0,
        speed_range: (0.0, 0.0),
        exit_probability: 0.0,
    };

    /// The share of objects moving in the long run of the stop/start chain: the chance an object present at the
    /// start moves.
    pub fn moving_share(&self) -> f64 {
        if self.start_probability + self.stop_probability > 0.0 {
            self.start_probability / (self.start_probability + self.stop_probability)
        } else {
            1.0
        }
    }
}

/// How one object enters and starts moving; an episode is made of these.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObjectPlan {
    /// The box when it appears.
    pub bbox: Aabb,
    /// The tick at which it appears; 0 for objects present at the start.
    pub entry_tick: u64,
    /// Initial heading in radians (0 is +x).
    pub heading: f64,
    /// Distance per tick while moving, in scene units.
    pub speed: f64,
    /// Whether it moves when it appears.
    pub moving: bool,
    /// Its motion rules: 0 for the scenario's own, `1 + i` for entry zone `i`'s
    /// ([`EpisodeLayout::zone_dynamics`]).
    pub class: u16,
}

/// One vehicle of the scene.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SceneObject {
    /// Stable id within the episode, 0-based, the index into [`Episode::objects`].
    pub id: u32,
    /// Current box.
    pub bbox: Aabb,
    /// Life phase.
    pub phase: ObjectPhase,
    /// Captured at high resolution at some tick.
    pub captured: bool,
    pub(super) entry_tick: u64,
    pub(super) heading: f64,
    pub(super) turn_rate: f64,
    pub(super) speed: f64,
    pub(super) moving: bool,
    pub(super) class: u16,
}

impl SceneObject {
    /// The index of its motion rules: 0 for the scenario's own, `1 + i` for entry zone `i`'s.
    pub fn class(&self) -> u16 {
        self.class
    }

    /// Whether the object is in the scene and not yet captured: what the agent sees.
    pub fn is_visible(&self) -> bool {
        self.phase == ObjectPhase::Present && !self.captured
    }
}

/// The boxes of one replayed object, tick by tick from its entry: `boxes[k]` is its box at tick
/// `entry_tick + k`, `None` where the tracker missed it (the object keeps its last box). It leaves after the
/// last tick.
#[derive(Debug, Clone, PartialEq)]
pub struct ScriptedTrack {
    /// Boxes from the entry tick on.
    pub boxes: Vec<Option<Aabb>>,
}

/// One tick of an object's motion. The number of draws depends only on the object's own state, never on the
/// sensors.
pub(super) fn advance(object: &mut SceneObject, dynamics: &ObjectDynamics, rng: &mut Pcg64Mcg) {
    if object.moving {
        if rng.random_bool(dynamics.stop_probability) {
            object.moving = false;
            return;
        }
        let jitter = dynamics.turn_rate_jitter;
        if jitter > 0.0 {
            object.turn_rate += rng.random_range(-jitter..=jitter);
        }
        object.turn_rate = object.turn_rate.clamp(-dynamics.max_turn_rate, dynamics.max_turn_rate);
        object.heading += object.turn_rate;
        if rng.random_bool(dynamics.reverse_probability) {
            object.heading += std::f64::consts::PI;
        }
        // The traffic options draw only when set, so the paper's scene keeps its exact sequence of draws.
        if dynamics.heading_noise > 0.0 {
            let step: f64 = rng.sample(StandardNormal);
            object.heading += dynamics.heading_noise * step;
        }
        if dynamics.speed_noise > 0.0 {
            let step: f64 = rng.sample(StandardNormal);
            let (low, high) = dynamics.speed_range;
            object.speed = (object.speed * (dynamics.speed_noise * step).exp()).clamp(low, high);
        }
        let (sin, cos) = object.heading.sin_cos();
        object.bbox = object.bbox.translated(cos * object.speed, sin * object.speed);
    } else if rng.random_bool(dynamics.start_probability) {
        object.moving = true;
    }
}
