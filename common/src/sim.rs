//! The abstract scene simulator of the paper's section 4.1.
//!
//! The scene is the square [-1, 1] × [-1, 1]. Objects (vehicles) and sensor views are axis-aligned boxes. Each
//! agent step every sensor applies one [`Action`], then the scene runs `ticks_per_step` simulation ticks. A tick:
//! 1. objects whose entry tick has come appear (at the start for initial objects, at a border otherwise);
//! 2. every present object moves: it may stop or start, its turn rate drifts, it may reverse;
//! 3. objects whose centre has left the scene are gone for good;
//! 4. every uncaptured object whose box lies inside a sensor view (by the required fraction) is captured, and
//!    each such first capture earns the team +1.
//!
//! An episode is a pure function of (config, seed). The random draws of the object dynamics never depend on what
//! the sensors do, so every policy run on the same seed faces the same traffic.

use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64Mcg;

use crate::config::{ScenarioConfig, Span};

/// Half the side of the scene: coordinates run from `-SCENE_HALF` to `SCENE_HALF`.
pub const SCENE_HALF: f64 = 1.0;
/// The side of the scene in scene units; config fractions are multiplied by it.
pub const SCENE_SIDE: f64 = 2.0 * SCENE_HALF;

/// One sensor decision. The discriminants are the policy's output indices.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Action {
    /// Do nothing.
    Stay = 0,
    /// Move towards +y.
    Up = 1,
    /// Move towards -y.
    Down = 2,
    /// Move towards -x.
    Left = 3,
    /// Move towards +x.
    Right = 4,
}

impl Action {
    /// Every action, in index order.
    pub const ALL: [Action; 5] = [Action::Stay, Action::Up, Action::Down, Action::Left, Action::Right];
    /// The four moves, without `Stay`.
    pub const MOVES: [Action; 4] = [Action::Up, Action::Down, Action::Left, Action::Right];
    /// Number of actions, the width of the policy head.
    pub const COUNT: usize = 5;

    /// The action with this output index, if any.
    pub fn from_index(index: usize) -> Option<Self> {
        Self::ALL.get(index).copied()
    }

    /// The output index of this action.
    pub fn index(self) -> usize {
        self as usize
    }

    /// The unit direction of this action.
    pub fn direction(self) -> (f64, f64) {
        match self {
            Action::Stay => (0.0, 0.0),
            Action::Up => (0.0, 1.0),
            Action::Down => (0.0, -1.0),
            Action::Left => (-1.0, 0.0),
            Action::Right => (1.0, 0.0),
        }
    }
}

/// An axis-aligned box given by its min and max corners.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Aabb {
    /// Left edge.
    pub x0: f64,
    /// Bottom edge.
    pub y0: f64,
    /// Right edge.
    pub x1: f64,
    /// Top edge.
    pub y1: f64,
}

impl Aabb {
    /// The box with this centre and size.
    pub fn centred(cx: f64, cy: f64, width: f64, height: f64) -> Self {
        Self { x0: cx - width / 2.0, y0: cy - height / 2.0, x1: cx + width / 2.0, y1: cy + height / 2.0 }
    }

    /// The whole scene.
    pub fn scene() -> Self {
        Self { x0: -SCENE_HALF, y0: -SCENE_HALF, x1: SCENE_HALF, y1: SCENE_HALF }
    }

    /// Width in scene units.
    pub fn width(&self) -> f64 {
        self.x1 - self.x0
    }

    /// Height in scene units.
    pub fn height(&self) -> f64 {
        self.y1 - self.y0
    }

    /// Area in square scene units.
    pub fn area(&self) -> f64 {
        self.width() * self.height()
    }

    /// The centre point.
    pub fn centre(&self) -> (f64, f64) {
        ((self.x0 + self.x1) / 2.0, (self.y0 + self.y1) / 2.0)
    }

    /// Whether `inner` lies wholly inside this box (edges included).
    pub fn contains(&self, inner: &Aabb) -> bool {
        inner.x0 >= self.x0 && inner.x1 <= self.x1 && inner.y0 >= self.y0 && inner.y1 <= self.y1
    }

    /// Area of the overlap with `other`, 0 when they are apart.
    pub fn intersection_area(&self, other: &Aabb) -> f64 {
        let w = self.x1.min(other.x1) - self.x0.max(other.x0);
        let h = self.y1.min(other.y1) - self.y0.max(other.y0);
        if w > 0.0 && h > 0.0 { w * h } else { 0.0 }
    }

    /// This box moved by (dx, dy).
    pub fn translated(&self, dx: f64, dy: f64) -> Self {
        Self { x0: self.x0 + dx, y0: self.y0 + dy, x1: self.x1 + dx, y1: self.y1 + dy }
    }

    /// `[x0, y0, x1, y1]`, as traces write boxes.
    pub fn corners(&self) -> [f64; 4] {
        [self.x0, self.y0, self.x1, self.y1]
    }
}

/// Whether `view` captures `object_box`: the share of the box's area inside the view reaches `required_fraction`.
/// A fraction of 1 means plain containment, which needs no area arithmetic and so has no rounding at the edges.
pub fn captures(view: &Aabb, object_box: &Aabb, required_fraction: f64) -> bool {
    if required_fraction >= 1.0 {
        view.contains(object_box)
    } else {
        view.intersection_area(object_box) >= required_fraction * object_box.area()
    }
}

/// A narrow-view camera.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sensor {
    /// The area this camera sees at high resolution.
    pub view: Aabb,
    /// Distance moved per agent step, in scene units.
    pub speed: f64,
}

impl Sensor {
    /// Moves the view by one action, then clamps it so that it stays inside the scene.
    pub fn apply(&mut self, action: Action) {
        let (ux, uy) = action.direction();
        let moved = self.view.translated(ux * self.speed, uy * self.speed);
        let dx = clamp_shift(moved.x0, moved.x1);
        let dy = clamp_shift(moved.y0, moved.y1);
        self.view = moved.translated(dx, dy);
    }
}

/// The shift that brings the interval [lo, hi] back inside the scene (intervals never exceed the scene's side).
fn clamp_shift(lo: f64, hi: f64) -> f64 {
    if lo < -SCENE_HALF {
        -SCENE_HALF - lo
    } else if hi > SCENE_HALF {
        SCENE_HALF - hi
    } else {
        0.0
    }
}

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
}

impl ObjectDynamics {
    /// Objects that never move: useful for hand-made scenes.
    pub const FROZEN: ObjectDynamics = ObjectDynamics {
        stop_probability: 0.0,
        start_probability: 0.0,
        reverse_probability: 0.0,
        max_turn_rate: 0.0,
        turn_rate_jitter: 0.0,
    };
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
}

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
    entry_tick: u64,
    heading: f64,
    turn_rate: f64,
    speed: f64,
    moving: bool,
}

impl SceneObject {
    /// Whether the object is in the scene and not yet captured: what the agent sees.
    pub fn is_visible(&self) -> bool {
        self.phase == ObjectPhase::Present && !self.captured
    }
}

/// What one tick did, for observers such as the trace writer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TickReport {
    /// Index of the tick, from 0.
    pub tick: u64,
    /// Index of the agent step the tick belongs to, from 0.
    pub agent_step: u32,
    /// First captures in this tick.
    pub reward: u32,
}

/// The boxes of one replayed object, tick by tick from its entry: `boxes[k]` is its box at tick
/// `entry_tick + k`, `None` where the tracker missed it (the object keeps its last box). It leaves after the
/// last tick.
#[derive(Debug, Clone, PartialEq)]
pub struct ScriptedTrack {
    /// Boxes from the entry tick on.
    pub boxes: Vec<Option<Aabb>>,
}

/// One running episode.
#[derive(Debug, Clone)]
pub struct Episode {
    seed: u64,
    /// Replayed objects move along these instead of by the dynamics; indexed by object id.
    script: Option<std::sync::Arc<Vec<ScriptedTrack>>>,
    rng: Pcg64Mcg,
    sensors: Vec<Sensor>,
    objects: Vec<SceneObject>,
    /// Ids of present objects, in order of arrival.
    present: Vec<u32>,
    /// Ids of pending objects, latest entry first, so the next to enter is at the end.
    arrivals: Vec<u32>,
    dynamics: ObjectDynamics,
    required_fraction: f64,
    ticks_per_step: u32,
    agent_steps: u32,
    tick: u64,
    agent_step: u32,
    captured: u32,
    appeared: u32,
    /// First captures credited to each sensor in the last agent step.
    sensor_rewards: Vec<u32>,
}

impl Episode {
    /// Draws an episode from the config; the same (config, seed) always gives the same episode.
    pub fn new(config: &ScenarioConfig, seed: u64) -> Self {
        let mut rng = Pcg64Mcg::seed_from_u64(seed);
        let layout = draw_layout(config, &mut rng);
        Self::with_rng(layout, seed, rng)
    }

    /// An episode from an explicit layout (hand-made scenes, replayed tracks); `seed` drives the dynamics.
    pub fn from_layout(layout: EpisodeLayout, seed: u64) -> Self {
        Self::with_rng(layout, seed, Pcg64Mcg::seed_from_u64(seed))
    }

    /// An episode whose objects follow recorded tracks (real tracker output, say) instead of the dynamics: object
    /// `i` of `layout` enters at its `entry_tick` and then takes the boxes of `tracks[i]`, one a tick.
    ///
    /// # Panics
    /// If `tracks` and `layout.objects` differ in length, or a track is empty.
    pub fn from_tracks(layout: EpisodeLayout, tracks: Vec<ScriptedTrack>, seed: u64) -> Self {
        assert_eq!(tracks.len(), layout.objects.len(), "one track an object");
        assert!(tracks.iter().all(|t| !t.boxes.is_empty()), "every track has a box");
        let mut episode = Self::with_rng(layout, seed, Pcg64Mcg::seed_from_u64(seed));
        episode.script = Some(std::sync::Arc::new(tracks));
        episode
    }

    fn with_rng(layout: EpisodeLayout, seed: u64, rng: Pcg64Mcg) -> Self {
        assert!(layout.ticks_per_step >= 1, "an agent step needs at least one tick");
        let objects: Vec<SceneObject> = layout
            .objects
            .iter()
            .enumerate()
            .map(|(index, plan)| SceneObject {
                id: u32::try_from(index).expect("fewer than 2^32 objects"),
                bbox: plan.bbox,
                phase: ObjectPhase::Pending,
                captured: false,
                entry_tick: plan.entry_tick,
                heading: plan.heading,
                turn_rate: 0.0,
                speed: plan.speed,
                moving: plan.moving,
            })
            .collect();
        let mut arrivals: Vec<u32> = objects.iter().map(|o| o.id).collect();
        // Latest first; ties by id so the order is fixed.
        arrivals.sort_by_key(|&id| std::cmp::Reverse((objects[id as usize].entry_tick, id)));
        let sensor_count = layout.sensors.len();
        let mut episode = Self {
            sensor_rewards: vec![0; sensor_count],
            seed,
            script: None,
            rng,
            sensors: layout.sensors,
            present: Vec::with_capacity(objects.len()),
            objects,
            arrivals,
            dynamics: layout.dynamics,
            required_fraction: layout.required_fraction,
            ticks_per_step: layout.ticks_per_step,
            agent_steps: layout.agent_steps,
            tick: 0,
            agent_step: 0,
            captured: 0,
            appeared: 0,
        };
        // Objects present at the start are in the first observation. Captures happen only in ticks, so that the
        // rewards of an episode always add up to its captures.
        episode.admit_arrivals();
        episode
    }

    /// The seed the episode was made from.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// The sensors, in a fixed order.
    pub fn sensors(&self) -> &[Sensor] {
        &self.sensors
    }

    /// Every object of the episode, pending and gone ones included, indexed by id.
    pub fn objects(&self) -> &[SceneObject] {
        &self.objects
    }

    /// Ids of the objects in the scene, in order of arrival.
    pub fn present_ids(&self) -> &[u32] {
        &self.present
    }

    /// The objects in the scene, in order of arrival.
    pub fn present_objects(&self) -> impl Iterator<Item = &SceneObject> + '_ {
        self.present.iter().map(|&id| &self.objects[id as usize])
    }

    /// The objects the agent sees: present and not yet captured.
    pub fn visible_objects(&self) -> impl Iterator<Item = &SceneObject> + '_ {
        self.present_objects().filter(|o| !o.captured)
    }

    /// Ticks run so far.
    pub fn tick(&self) -> u64 {
        self.tick
    }

    /// Agent steps taken so far.
    pub fn agent_step(&self) -> u32 {
        self.agent_step
    }

    /// Simulation ticks per agent step.
    pub fn ticks_per_step(&self) -> u32 {
        self.ticks_per_step
    }

    /// The capture rule.
    pub fn required_fraction(&self) -> f64 {
        self.required_fraction
    }

    /// Agent steps the episode lasts. For evaluation and tests; a policy must not read it (the paper's agent does
    /// not know when the scenario ends).
    pub fn agent_step_limit(&self) -> u32 {
        self.agent_steps
    }

    /// Whether the episode has ended.
    pub fn is_done(&self) -> bool {
        self.agent_step >= self.agent_steps
    }

    /// Objects captured so far.
    pub fn captured(&self) -> u32 {
        self.captured
    }

    /// Objects that have appeared so far.
    pub fn appeared(&self) -> u32 {
        self.appeared
    }

    /// First captures of the last agent step credited to each sensor: an object goes to the first sensor (in
    /// sensor order) whose view holds it. Sums to the step's team reward.
    pub fn sensor_rewards(&self) -> &[u32] {
        &self.sensor_rewards
    }

    /// Runs one agent step: each sensor applies its action, then the scene runs its ticks. Returns the team
    /// reward, the number of first captures.
    pub fn step(&mut self, actions: &[Action]) -> u32 {
        self.step_observed(actions, |_, _| {})
    }

    /// [`Episode::step`], calling `on_tick` after each tick with the scene as that tick left it.
    ///
    /// # Panics
    /// If the episode is done, or `actions` has not one action per sensor.
    pub fn step_observed(&mut self, actions: &[Action], mut on_tick: impl FnMut(&Episode, TickReport)) -> u32 {
        assert!(!self.is_done(), "step called on a finished episode");
        assert_eq!(actions.len(), self.sensors.len(), "one action per sensor");
        for (sensor, &action) in self.sensors.iter_mut().zip(actions) {
            sensor.apply(action);
        }
        self.sensor_rewards.iter_mut().for_each(|r| *r = 0);
        let mut reward = 0;
        for _ in 0..self.ticks_per_step {
            let tick_reward = self.run_tick();
            reward += tick_reward;
            let report = TickReport { tick: self.tick - 1, agent_step: self.agent_step, reward: tick_reward };
            on_tick(self, report);
        }
        self.agent_step += 1;
        reward
    }

    fn run_tick(&mut self) -> u32 {
        if let Some(script) = self.script.clone() {
            // A replayed tick moves the scene to the next recorded frame: tick t shows frame `first + t`.
            self.tick += 1;
            self.admit_arrivals();
            let tick = self.tick;
            let objects = &mut self.objects;
            self.present.retain(|&id| {
                let object = &mut objects[id as usize];
                let track = &script[id as usize].boxes;
                match track.get((tick - object.entry_tick) as usize) {
                    Some(seen) => {
                        if let Some(bbox) = seen {
                            object.bbox = *bbox;
                        }
                        true
                    }
                    None => {
                        object.phase = ObjectPhase::Left;
                        false
                    }
                }
            });
            return self.capture_visible();
        }
        self.admit_arrivals();
        for &id in &self.present {
            advance(&mut self.objects[id as usize], &self.dynamics, &mut self.rng);
        }
        let objects = &mut self.objects;
        self.present.retain(|&id| {
            let object = &mut objects[id as usize];
            let (cx, cy) = object.bbox.centre();
            let inside = cx.abs() <= SCENE_HALF && cy.abs() <= SCENE_HALF;
            if !inside {
                object.phase = ObjectPhase::Left;
            }
            inside
        });
        self.tick += 1;
        self.capture_visible()
    }

    /// Moves the objects whose entry tick has come into the scene.
    fn admit_arrivals(&mut self) {
        while let Some(&id) = self.arrivals.last() {
            let object = &mut self.objects[id as usize];
            if object.entry_tick > self.tick {
                break;
            }
            self.arrivals.pop();
            object.phase = ObjectPhase::Present;
            self.present.push(id);
            self.appeared += 1;
        }
    }

    /// Marks every visible object that a sensor view captures; returns how many.
    fn capture_visible(&mut self) -> u32 {
        let mut newly = 0;
        for &id in &self.present {
            let object = &mut self.objects[id as usize];
            if object.captured {
                continue;
            }
            if let Some(sensor) =
                self.sensors.iter().position(|s| captures(&s.view, &object.bbox, self.required_fraction))
            {
                object.captured = true;
                self.sensor_rewards[sensor] += 1;
                newly += 1;
            }
        }
        self.captured += newly;
        newly
    }
}

/// One tick of an object's motion. The number of draws depends only on the object's own state, never on the
/// sensors.
fn advance(object: &mut SceneObject, dynamics: &ObjectDynamics, rng: &mut Pcg64Mcg) {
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
        let (sin, cos) = object.heading.sin_cos();
        object.bbox = object.bbox.translated(cos * object.speed, sin * object.speed);
    } else if rng.random_bool(dynamics.start_probability) {
        object.moving = true;
    }
}

fn draw_span_f64(rng: &mut Pcg64Mcg, span: Span<f64>) -> f64 {
    if span.min == span.max { span.min } else { rng.random_range(span.min..=span.max) }
}

fn draw_span_u32(rng: &mut Pcg64Mcg, span: Span<u32>) -> u32 {
    rng.random_range(span.min..=span.max)
}

/// A uniform point for the centre of a box of this size, so that the box lies in the scene.
fn draw_centre(rng: &mut Pcg64Mcg, extent: f64) -> f64 {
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

#[cfg(test)]
mod tests {
    use super::*;

    fn still_object(cx: f64, cy: f64, size: f64, entry_tick: u64) -> ObjectPlan {
        ObjectPlan { bbox: Aabb::centred(cx, cy, size, size), entry_tick, heading: 0.0, speed: 0.0, moving: false }
    }

    fn layout(sensors: Vec<Sensor>, objects: Vec<ObjectPlan>) -> EpisodeLayout {
        EpisodeLayout {
            sensors,
            objects,
            agent_steps: 10,
            ticks_per_step: 1,
            required_fraction: 1.0,
            dynamics: ObjectDynamics::FROZEN,
        }
    }

    #[test]
    fn sensor_is_clamped_at_the_border() {
        let mut sensor = Sensor { view: Aabb::centred(0.9, 0.0, 0.2, 0.2), speed: 0.5 };
        sensor.apply(Action::Right);
        assert_eq!(sensor.view.x1, 1.0);
        assert!((sensor.view.x0 - 0.8).abs() < 1e-12);
        sensor.apply(Action::Up);
        assert!((sensor.view.y1 - 0.6).abs() < 1e-12);
    }

    #[test]
    fn capture_needs_the_whole_box_by_default() {
        let view = Aabb::centred(0.0, 0.0, 0.4, 0.4);
        assert!(captures(&view, &Aabb::centred(0.1, 0.1, 0.1, 0.1), 1.0));
        assert!(!captures(&view, &Aabb::centred(0.19, 0.0, 0.1, 0.1), 1.0));
        // Half the box inside is enough at 0.5.
        assert!(captures(&view, &Aabb::centred(0.2, 0.0, 0.1, 0.1), 0.5));
        assert!(!captures(&view, &Aabb::centred(0.23, 0.0, 0.1, 0.1), 0.5));
    }

    #[test]
    fn first_capture_is_rewarded_once() {
        let sensors = vec![Sensor { view: Aabb::centred(-0.5, 0.0, 0.4, 0.4), speed: 0.5 }];
        let objects = vec![still_object(0.0, 0.0, 0.1, 0), still_object(-0.5, 0.0, 0.1, 0)];
        let mut episode = Episode::from_layout(layout(sensors, objects), 7);
        assert_eq!(episode.captured(), 0);
        // Staying captures the object under the view; moving right then captures the other.
        assert_eq!(episode.step(&[Action::Stay]), 1);
        assert_eq!(episode.step(&[Action::Right]), 1);
        assert_eq!(episode.step(&[Action::Left]), 0);
        assert_eq!((episode.captured(), episode.appeared()), (2, 2));
    }

    #[test]
    fn objects_enter_at_their_tick_and_leave_across_the_border() {
        let mut leaving = still_object(0.95, 0.0, 0.05, 0);
        leaving.moving = true;
        leaving.speed = 0.1;
        let objects = vec![leaving, still_object(0.0, 0.0, 0.05, 3)];
        let mut episode = Episode::from_layout(layout(vec![], objects), 1);
        assert_eq!(episode.present_ids(), &[0]);
        episode.step(&[]);
        assert!(episode.present_ids().is_empty());
        assert_eq!(episode.objects()[0].phase, ObjectPhase::Left);
        episode.step(&[]);
        episode.step(&[]);
        assert!(episode.present_ids().is_empty());
        episode.step(&[]);
        assert_eq!(episode.present_ids(), &[1]);
        assert_eq!(episode.appeared(), 2);
    }

    #[test]
    fn episode_ends_at_its_drawn_step() {
        let config = ScenarioConfig::default();
        let mut episode = Episode::new(&config, 3);
        let limit = episode.agent_step_limit();
        assert!(config.episode.agent_steps.min <= limit && limit <= config.episode.agent_steps.max);
        let actions = vec![Action::Stay; episode.sensors().len()];
        for _ in 0..limit {
            assert!(!episode.is_done());
            episode.step(&actions);
        }
        assert!(episode.is_done());
        assert_eq!(episode.tick(), u64::from(limit) * u64::from(episode.ticks_per_step()));
    }
}
