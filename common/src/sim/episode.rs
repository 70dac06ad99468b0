//! The episode: sensors and objects in the scene, stepped one agent step (and its ticks) at a time, with the
//! captures and the team reward.

use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64Mcg;

use crate::config::ScenarioConfig;

use super::*;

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
    /// Ids of pending objects, latest entry first, so the next to enter is at the end (successors of id
    /// switches enter by their predecessors' switches instead, and are not among them).
    arrivals: Vec<u32>,
    /// Per object, the id switch that ends its track ([`EpisodeLayout::switches`]); empty for none.
    switches: Vec<Option<IdSwitch>>,
    /// Motion rules by object class: the scenario's own, then each entry zone's.
    dynamics: Vec<ObjectDynamics>,
    exit_region: Aabb,
    required_fraction: f64,
    ticks_per_step: u32,
    agent_steps: u32,
    tick: u64,
    agent_step: u32,
    captured: u32,
    appeared: u32,
    /// First captures credited to each sensor in the last agent step.
    sensor_rewards: Vec<u32>,
    /// Per object, who could have captured it in the last agent step: [`HOLDER_UNHELD`], [`HOLDER_DONE`],
    /// [`HOLDER_SHARED`] or the index of the one sensor whose view alone held it (see
    /// [`Episode::difference_rewards`]).
    holders: Vec<u32>,
    /// Objects first captured in the last agent step.
    step_captures: Vec<u32>,
    /// The last agent step's difference rewards.
    difference_rewards: Vec<u32>,
}

/// An object no view has held in this agent step.
const HOLDER_UNHELD: u32 = u32::MAX;
/// An object out of this step's account: captured before it (or not yet arrived).
const HOLDER_DONE: u32 = u32::MAX - 1;
/// An object held in this step by two views at once, or by two different views at different ticks: the team
/// captures it this step without any one of them.
const HOLDER_SHARED: u32 = u32::MAX - 2;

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
        assert!(
            layout.objects.iter().all(|o| usize::from(o.class) <= layout.zone_dynamics.len()),
            "every object's class has its motion rules (0, or 1 + an index of zone_dynamics)"
        );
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
                class: plan.class,
            })
            .collect();
        let mut arrivals: Vec<u32> = objects.iter().filter(|o| o.entry_tick != SUCCESSOR_ENTRY).map(|o| o.id).collect();
        // Latest first; ties by id so the order is fixed.
        arrivals.sort_by_key(|&id| std::cmp::Reverse((objects[id as usize].entry_tick, id)));
        let sensor_count = layout.sensors.len();
        let mut episode = Self {
            sensor_rewards: vec![0; sensor_count],
            holders: vec![HOLDER_DONE; objects.len()],
            step_captures: Vec::new(),
            difference_rewards: vec![0; sensor_count],
            seed,
            script: None,
            rng,
            sensors: layout.sensors,
            present: Vec::with_capacity(objects.len()),
            objects,
            arrivals,
            switches: layout.switches,
            dynamics: std::iter::once(layout.dynamics).chain(layout.zone_dynamics).collect(),
            exit_region: layout.exit_region,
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

    /// The sensors, to change by hand in tests (a counterfactual made by blinding one).
    #[cfg(test)]
    pub(super) fn sensors_mut(&mut self) -> &mut [Sensor] {
        &mut self.sensors
    }

    /// Each sensor's difference reward for the last agent step (Wolpert & Tumer's difference utility, the
    /// counterfactual COMA's baseline asks about, computed exactly by the simulator): the step's team reward less
    /// the team reward the same step would have earned without that sensor's view. An object counts for a sensor
    /// when its view alone held it in every tick of the step that any view held it; one that two views held
    /// counts for neither, since the team captures it without either. Within the step the counterfactual is exact
    /// (the objects' motion does not depend on the views); later steps are not replayed. Sums to at most the team
    /// reward.
    pub fn difference_rewards(&self) -> &[u32] {
        &self.difference_rewards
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
        self.step_captures.clear();
        for &id in &self.present {
            let id = id as usize;
            self.holders[id] = if self.objects[id].captured { HOLDER_DONE } else { HOLDER_UNHELD };
        }
        let mut reward = 0;
        for _ in 0..self.ticks_per_step {
            let tick_reward = self.run_tick();
            reward += tick_reward;
            let report = TickReport { tick: self.tick - 1, agent_step: self.agent_step, reward: tick_reward };
            on_tick(self, report);
        }
        self.agent_step += 1;
        self.difference_rewards.iter_mut().for_each(|r| *r = 0);
        for &id in &self.step_captures {
            let holder = self.holders[id as usize];
            if (holder as usize) < self.sensors.len() {
                self.difference_rewards[holder as usize] += 1;
            }
        }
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
            let object = &mut self.objects[id as usize];
            advance(object, &self.dynamics[usize::from(object.class)], &mut self.rng);
        }
        let (objects, dynamics, rng, exit) = (&mut self.objects, &self.dynamics, &mut self.rng, &self.exit_region);
        self.present.retain(|&id| {
            let object = &mut objects[id as usize];
            let (cx, cy) = object.bbox.centre();
            let mut inside = cx >= exit.x0 && cx <= exit.x1 && cy >= exit.y0 && cy <= exit.y1;
            // An exit inside the scene draws only when the option is set (the paper's scene draws nothing here).
            let exit_probability = dynamics[usize::from(object.class)].exit_probability;
            if inside && exit_probability > 0.0 && rng.random_bool(exit_probability) {
                inside = false;
            }
            if !inside {
                object.phase = ObjectPhase::Left;
            }
            inside
        });
        if !self.switches.is_empty() {
            self.switch_ids();
        }
        self.tick += 1;
        self.capture_visible()
    }

    /// Ends the tracks whose id switch is due in the tick being run: each such object leaves, and its successor
    /// takes its box and motion, uncaptured, as an arrival of this tick.
    fn switch_ids(&mut self) {
        let now = self.tick + 1;
        let mut index = 0;
        while index < self.present.len() {
            let id = self.present[index] as usize;
            let old = self.objects[id];
            let Some(switch) = self.switches[id].filter(|s| now >= old.entry_tick + s.after) else {
                index += 1;
                continue;
            };
            self.objects[id].phase = ObjectPhase::Left;
            let successor = switch.successor;
            self.objects[successor as usize] =
                SceneObject { id: successor, phase: ObjectPhase::Present, captured: false, entry_tick: now, ..old };
            self.holders[successor as usize] = HOLDER_UNHELD;
            // Out of the order of arrival, and in again at its end as this tick's arrival.
            self.present.remove(index);
            self.present.push(successor);
            self.appeared += 1;
        }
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
            self.holders[id as usize] = HOLDER_UNHELD;
            self.present.push(id);
            self.appeared += 1;
        }
    }

    /// Marks every visible object that a sensor view captures; returns how many. Also follows, for the difference
    /// rewards, which views held each object of this step's account.
    fn capture_visible(&mut self) -> u32 {
        let mut newly = 0;
        for &id in &self.present {
            let index = id as usize;
            let holder = self.holders[index];
            if holder == HOLDER_DONE || holder == HOLDER_SHARED {
                continue;
            }
            let object = &mut self.objects[index];
            let fraction = self.required_fraction;
            let mut holding =
                self.sensors.iter().enumerate().filter(|(_, s)| captures(&s.view, &object.bbox, fraction));
            let Some((first, _)) = holding.next() else { continue };
            let alone = holding.next().is_none();
            self.holders[index] = match holder {
                HOLDER_UNHELD if alone => first as u32,
                h if alone && h == first as u32 => h,
                _ => HOLDER_SHARED,
            };
            if !object.captured {
                object.captured = true;
                self.sensor_rewards[first] += 1;
                self.step_captures.push(id);
                newly += 1;
            }
        }
        self.captured += newly;
        newly
    }
}
