//! What knowing the future is worth: a planner that sees every object's true track (`oracle`, not a policy any
//! camera could run), and the bound no policy can pass (objects some sensor could reach at all).
//!
//! An episode's traffic does not depend on the sensors (object motion draws only on the objects' own state), so
//! a clone of the episode stepped ahead with every sensor staying gives each object's true box at every future
//! tick, whatever the sensors will do.
//!
//! Reaching a box is exact: a view moves one axis per agent step by its speed and is clamped into the scene, so
//! the centres it can reach along one axis lie on three lattices (straight from where it is, or through either
//! border, where the clamp restarts the lattice), and a centre pair is reachable in `k` steps when the moves along
//! x and along y add up to at most `k`. A box is capturable by a sensor at a tick when the view's centre can be
//! in the interval that holds the whole box (the default capture rule, `required_fraction` 1) by then.
//!
//! - [`Oracle`]: every agent step, for every sensor and every uncaptured object, the earliest step at which the
//!   sensor could hold the object wholly in view; pairs are assigned earliest first (ties: the object that leaves
//!   sooner), each sensor and object once, and each sensor takes the first move of its way there. A greedy plan
//!   over the true future, not an optimum: it is a lower bound on what foresight achieves.
//! - [`reachable`]: the objects of an episode that at least one sensor, from where it starts, could hold wholly
//!   in view at some tick while the object is in the scene. No policy captures more, so the share of the others
//!   is the part of the traffic no policy can capture.

use crate::config::ScenarioConfig;
use crate::eval::EpisodeOutcome;
use crate::policy::Policy;
use crate::sim::{Aabb, Action, Episode, SCENE_HALF, Sensor};

/// How far ahead, in agent steps, the oracle looks for a capture.
pub const HORIZON: usize = 120;

/// Slack on interval ends, so that a centre the simulator's repeated additions put a rounding error away from
/// an end still counts as inside (the bound errs towards reachable).
const SLACK: f64 = 1e-9;

/// One object's true boxes: from agent step `first_step` on, the boxes of each tick of each step it is present.
#[derive(Debug, Clone, Default)]
pub(crate) struct Track {
    pub(crate) first_step: usize,
    /// `steps[j]` holds the boxes of step `first_step + j`, one a tick in which the object is present.
    pub(crate) steps: Vec<Vec<Aabb>>,
}

/// The true future of an episode: every object's track, indexed by object id.
#[derive(Debug, Clone, Default)]
struct Future {
    /// The agent step the future was read from.
    start_step: usize,
    tracks: Vec<Track>,
    /// Objects that appeared by the end, those gone before their first tick ended included (an exit inside the
    /// scene can take one in the tick it enters): they count as appeared, as in every policy's table.
    appeared: u32,
}

impl Future {
    /// Steps a clone of `episode` to its end with every sensor staying, recording every present object's box.
    fn read(episode: &Episode) -> Self {
        let mut ahead = episode.clone();
        let start_step = episode.agent_step() as usize;
        let stays = vec![Action::Stay; ahead.sensors().len()];
        let mut tracks: Vec<Track> = vec![Track::default(); ahead.objects().len()];
        while !ahead.is_done() {
            let step = ahead.agent_step() as usize;
            ahead.step_observed(&stays, |scene, _| {
                for object in scene.present_objects() {
                    let track = &mut tracks[object.id as usize];
                    if track.steps.is_empty() {
                        track.first_step = step;
                    }
                    let index = step - track.first_step;
                    if track.steps.len() <= index {
                        track.steps.resize_with(index + 1, Vec::new);
                    }
                    track.steps[index].push(object.bbox);
                }
            });
        }
        Self { start_step, tracks, appeared: ahead.appeared() }
    }
}

/// The fewest moves along one axis that bring a view centre from `at` into `[lo, hi]`, the centre kept in
/// `[cmin, cmax]` by the clamp, with the direction of the first move (−1, 0 or +1); `None` when no centre of the
/// three lattices lies in the interval.
fn axis_moves(at: f64, (lo, hi): (f64, f64), speed: f64, (cmin, cmax): (f64, f64)) -> Option<(u32, i8)> {
    let (lo, hi) = (lo.max(cmin) - SLACK, hi.min(cmax) + SLACK);
    if lo > hi {
        return None;
    }
    if speed <= 0.0 {
        return (lo <= at && at <= hi).then_some((0, 0));
    }
    // The lattice through `from`, going the way `sign` says from there after `base` moves: the fewest moves
    // `n ≥ 0` with `from + sign·n·speed` in [lo, hi].
    let along = |from: f64, sign: f64| -> Option<u32> {
        let (a, b) = ((lo - from) * sign / speed, (hi - from) * sign / speed);
        let (first, last) = (a.min(b).ceil().max(0.0), a.max(b).floor());
        (first <= last).then_some(first as u32)
    };
    let mut best: Option<(u32, i8)> = None;
    let mut consider = |moves: Option<u32>, first_move: i8| {
        if let Some(moves) = moves
            && best.is_none_or(|(fewest, _)| moves < fewest)
        {
            best = Some((moves, if moves == 0 { 0 } else { first_move }));
        }
    };
    // Straight from here, either way (a move that would pass a border is clamped: then the border lattices).
    consider(along(at, 1.0).filter(|&n| at + f64::from(n) * speed <= cmax + SLACK), 1);
    consider(along(at, -1.0).filter(|&n| at - f64::from(n) * speed >= cmin - SLACK), -1);
    // Through a border: the moves to reach it, then back along its lattice.
    let to_max = ((cmax - at) / speed - SLACK).ceil().max(0.0) as u32;
    consider(along(cmax, -1.0).map(|n| to_max + n), if to_max > 0 { 1 } else { -1 });
    let to_min = ((at - cmin) / speed - SLACK).ceil().max(0.0) as u32;
    consider(along(cmin, 1.0).map(|n| to_min + n), if to_min > 0 { -1 } else { 1 });
    best
}

/// How `sensor` can hold `bbox` wholly in view: the moves along x and along y, with the first move of each.
fn moves_to_hold(sensor: &Sensor, bbox: &Aabb) -> Option<((u32, i8), (u32, i8))> {
    let (cx, cy) = sensor.view.centre();
    let (half_w, half_h) = (sensor.view.width() / 2.0, sensor.view.height() / 2.0);
    // The centres whose view holds the box; the clamp keeps the centre half a view inside the scene.
    let x =
        axis_moves(cx, (bbox.x1 - half_w, bbox.x0 + half_w), sensor.speed, (half_w - SCENE_HALF, SCENE_HALF - half_w))?;
    let y =
        axis_moves(cy, (bbox.y1 - half_h, bbox.y0 + half_h), sensor.speed, (half_h - SCENE_HALF, SCENE_HALF - half_h))?;
    Some((x, y))
}

/// The first step (counted from now, 0 for the coming step) at which `sensor` could hold the object of `track`
/// wholly in view, looking at most `horizon` steps ahead, with the first action of its way there.
fn earliest_hold(sensor: &Sensor, track: &Track, now: usize, horizon: usize) -> Option<(usize, Action)> {
    let from = now.max(track.first_step);
    let last = (track.first_step + track.steps.len()).min(now + horizon);
    for step in from..last {
        // Actions at steps now..=step are taken before that step's ticks: step - now + 1 moves.
        let budget = (step - now + 1) as u32;
        for bbox in &track.steps[step - track.first_step] {
            if let Some(((mx, sx), (my, sy))) = moves_to_hold(sensor, bbox)
                && mx + my <= budget
            {
                // The axis with more moves to make first, as the greedy rule does; none left: stay.
                let action = match (mx, my) {
                    (0, 0) => Action::Stay,
                    _ if mx >= my => {
                        if sx > 0 {
                            Action::Right
                        } else {
                            Action::Left
                        }
                    }
                    _ => {
                        if sy > 0 {
                            Action::Up
                        } else {
                            Action::Down
                        }
                    }
                };
                return Some((step - now, action));
            }
        }
    }
    None
}

/// What the oracle knows of the future.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Foresight {
    /// Every object's true track, those still to enter included: the oracle.
    #[default]
    Everything,
    /// The true tracks of the objects in the scene now, nothing of those still to enter: a diagnostic that
    /// splits the oracle's lead into what knowing the arrivals is worth and what knowing the present objects'
    /// motion is worth.
    PresentObjects,
}

/// The planner that sees the future (module docs). Labelled `oracle (sees the future)` in every table.
#[derive(Debug, Clone, Default)]
pub struct Oracle {
    future: Future,
    foresight: Foresight,
    scratch: Assignment,
}

impl Oracle {
    /// The name tables give it, saying it is not a real policy.
    pub const LABEL: &'static str = "oracle (sees the future)";

    /// An oracle that knows `foresight` of the future.
    pub fn with_foresight(foresight: Foresight) -> Self {
        Self { foresight, ..Self::default() }
    }

    /// The object each sensor heads for after the last [`Policy::act`], by sensor; `None` where it holds
    /// nothing.
    pub(crate) fn targets(&self) -> &[Option<usize>] {
        self.scratch.targets()
    }
}

/// A privileged teacher that mixes the two planners: each sensor takes the [`Oracle`]'s action where the oracle
/// sends it to an object still to enter (waiting for an arrival, what no present-only rule can know), and the
/// present-only [`crate::planner::Planner`]'s action otherwise (the same assignment over what a camera sees, so
/// a policy can follow it exactly). `mixed` as `imitation_teacher`; a training-time teacher only, like the
/// oracle.
#[derive(Debug, Clone, Default)]
pub struct MixedTeacher {
    oracle: Oracle,
    planner: crate::planner::Planner,
    planned: Vec<Action>,
}

impl MixedTeacher {
    /// The name tables give it, saying it is not a real policy.
    pub const LABEL: &'static str = "mixed (sees the future)";
}

impl Policy for MixedTeacher {
    fn begin_episode(&mut self, episode: &Episode, seed: u64) {
        self.oracle.begin_episode(episode, seed);
        self.planner.begin_episode(episode, seed);
    }

    fn act(&mut self, episode: &Episode, actions: &mut [Action]) {
        self.oracle.act(episode, actions);
        self.planned.clear();
        self.planned.resize(actions.len(), Action::Stay);
        self.planner.act(episode, &mut self.planned);
        let objects = episode.objects();
        for (sensor, target) in self.oracle.targets().iter().enumerate() {
            let arrival = target.is_some_and(|id| !objects[id].is_visible());
            if !arrival {
                actions[sensor] = self.planned[sensor];
            }
        }
    }
}

impl Policy for Oracle {
    fn begin_episode(&mut self, episode: &Episode, _seed: u64) {
        self.future = Future::read(episode);
    }

    fn act(&mut self, episode: &Episode, actions: &mut [Action]) {
        let now = episode.agent_step() as usize;
        if now < self.future.start_step || self.future.tracks.len() != episode.objects().len() {
            // Asked about another episode than the one it read: read this one.
            self.future = Future::read(episode);
        }
        let present = |id: usize| episode.objects()[id].is_visible();
        let known = |id: usize| self.foresight == Foresight::Everything || present(id);
        let tracks =
            self.future.tracks.iter().enumerate().filter(|&(id, _)| known(id) && !episode.objects()[id].captured);
        self.scratch.assign(episode.sensors(), tracks, now, HORIZON, actions);
    }
}

/// The oracle's assignment of sensors to the objects they can hold soonest, with its buffers.
#[derive(Debug, Clone, Default)]
pub(crate) struct Assignment {
    /// (steps to the hold, steps the object has left, sensor, object, first action).
    pairs: Vec<(usize, usize, usize, usize, Action)>,
    sensor_taken: Vec<bool>,
    object_taken: Vec<bool>,
    /// The object each sensor heads for after the last [`Assignment::assign`]; `None` for a sensor that stays
    /// because it can hold nothing.
    targets: Vec<Option<usize>>,
}

impl Assignment {
    /// Writes every sensor's action: every (sensor, track) pair that can meet within `horizon` steps of `now`,
    /// earliest first (ties: the object that leaves sooner), each sensor and track once, each sensor taking the
    /// first move of its way there; a sensor left over heads for its own earliest hold, taken or not; a sensor
    /// that can hold nothing stays. `tracks` are `(object id, track)`.
    pub(crate) fn assign<'a>(
        &mut self,
        sensors: &[Sensor],
        tracks: impl Iterator<Item = (usize, &'a Track)>,
        now: usize,
        horizon: usize,
        actions: &mut [Action],
    ) {
        self.pairs.clear();
        let mut objects = 0;
        for (id, track) in tracks {
            objects = objects.max(id + 1);
            if track.first_step + track.steps.len() <= now {
                continue;
            }
            let leaves = track.first_step + track.steps.len() - now;
            for (index, sensor) in sensors.iter().enumerate() {
                if let Some((steps, action)) = earliest_hold(sensor, track, now, horizon) {
                    self.pairs.push((steps, leaves, index, id, action));
                }
            }
        }
        self.pairs.sort_by_key(|&(steps, leaves, sensor, id, _)| (steps, leaves, sensor, id));
        actions.fill(Action::Stay);
        self.sensor_taken.clear();
        self.sensor_taken.resize(sensors.len(), false);
        self.object_taken.clear();
        self.object_taken.resize(objects, false);
        self.targets.clear();
        self.targets.resize(sensors.len(), None);
        for &(_, _, sensor, id, action) in &self.pairs {
            if !self.sensor_taken[sensor] && !self.object_taken[id] {
                self.sensor_taken[sensor] = true;
                self.object_taken[id] = true;
                actions[sensor] = action;
                self.targets[sensor] = Some(id);
            }
        }
        for &(_, _, sensor, id, action) in &self.pairs {
            if !self.sensor_taken[sensor] {
                self.sensor_taken[sensor] = true;
                actions[sensor] = action;
                self.targets[sensor] = Some(id);
            }
        }
    }

    /// The object each sensor heads for after the last assignment, by sensor; `None` where it holds nothing.
    pub(crate) fn targets(&self) -> &[Option<usize>] {
        &self.targets
    }
}

/// The objects of the episode of `seed` that some sensor, from where it starts, could hold wholly in view at a
/// tick while the object is in the scene (`captured`), of those that appear (`appeared`): no policy captures
/// more. `None` for a capture rule other than the whole box, for which the reach is not worked out.
pub fn reachable(config: &ScenarioConfig, seed: u64) -> Option<EpisodeOutcome> {
    if config.capture.required_fraction < 1.0 {
        return None;
    }
    let episode = Episode::new(config, seed);
    let future = Future::read(&episode);
    let horizon = episode.agent_step_limit() as usize + 1;
    let appeared = future.appeared;
    let captured = future
        .tracks
        .iter()
        .filter(|track| episode.sensors().iter().any(|sensor| earliest_hold(sensor, track, 0, horizon).is_some()))
        .count() as u32;
    Some(EpisodeOutcome { seed, captured, appeared })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::run_episode;
    use crate::policy::Baseline;

    #[test]
    fn axis_moves_follow_the_lattices_and_the_clamp() {
        let range = (-0.9, 0.9);
        // Straight: 0.0 → [0.25, 0.3] at 0.1 a move is 3 moves right.
        assert_eq!(axis_moves(0.0, (0.25, 0.3), 0.1, range), Some((3, 1)));
        assert_eq!(axis_moves(0.0, (-0.3, -0.25), 0.1, range), Some((3, -1)));
        assert_eq!(axis_moves(0.0, (-0.05, 0.05), 0.1, range), Some((0, 0)), "already there");
        // [0.84, 0.86] lies between the lattice points 0.8 and 0.9 of both the straight and the border lattice.
        assert_eq!(axis_moves(0.0, (0.84, 0.86), 0.1, range), None);
        // From 0.05 the straight lattice (…, 0.75, 0.85) misses [0.78, 0.82]; through the border (9 moves, the
        // last clamped to 0.9) and one back (0.8): 10 moves, the first to the right.
        assert_eq!(axis_moves(0.05, (0.78, 0.82), 0.1, range), Some((10, 1)));
        assert_eq!(axis_moves(0.05, (0.87, 0.89), 0.1, range), None);
        assert_eq!(axis_moves(0.0, (0.95, 0.99), 0.1, range), None, "beyond the clamp");
    }

    /// The fewest moves to a centre in `[lo, hi]` by breadth-first search over the simulator's own moves and
    /// clamp (`Sensor::apply`), up to `limit` moves.
    fn searched(at: f64, (lo, hi): (f64, f64), speed: f64, width: f64, limit: u32) -> Option<u32> {
        let start = Sensor { view: Aabb::centred(at, 0.0, width, width), speed };
        let key = |sensor: &Sensor| (sensor.view.centre().0 * 1e9).round() as i64;
        let inside = |sensor: &Sensor| (lo - SLACK..=hi + SLACK).contains(&sensor.view.centre().0);
        let mut seen = std::collections::HashSet::from([key(&start)]);
        let mut frontier = vec![start];
        for moves in 0..=limit {
            if frontier.iter().any(inside) {
                return Some(moves);
            }
            let mut next = Vec::new();
            for sensor in &frontier {
                for action in [Action::Left, Action::Right] {
                    let mut moved = *sensor;
                    moved.apply(action);
                    if seen.insert(key(&moved)) {
                        next.push(moved);
                    }
                }
            }
            frontier = next;
        }
        None
    }

    proptest::proptest! {
        #[test]
        fn axis_moves_are_the_fewest_the_simulator_needs(
            at in -0.85f64..0.85,
            lo in -1.0f64..1.0,
            length in 0.0f64..0.1,
            speed in 0.03f64..0.3,
        ) {
            let width = 0.2;
            let range = (width / 2.0 - SCENE_HALF, SCENE_HALF - width / 2.0);
            let at = at.clamp(range.0, range.1);
            let target = (lo, lo + length);
            let limit = 80;
            let promised = axis_moves(at, target, speed, range).map(|(moves, _)| moves).filter(|&m| m <= limit);
            proptest::prop_assert_eq!(promised, searched(at, target, speed, width, limit));
        }
    }

    #[test]
    fn the_mixed_teacher_waits_for_arrivals_as_the_oracle_and_chases_the_present_as_the_planner() {
        use crate::planner::Planner;
        use crate::sim::{EpisodeLayout, ObjectDynamics, ObjectPlan};
        let still = |x: f64, entry_tick: u64| ObjectPlan {
            bbox: Aabb::centred(x, 0.0, 0.05, 0.05),
            entry_tick,
            heading: 0.0,
            speed: 0.0,
            moving: false,
            class: 0,
        };
        let episode = |objects: Vec<ObjectPlan>| {
            let sensor = |x: f64| Sensor { view: Aabb::centred(x, 0.0, 0.2, 0.2), speed: 0.1 };
            Episode::from_layout(
                EpisodeLayout {
                    sensors: vec![sensor(0.0), sensor(-0.3)],
                    objects,
                    agent_steps: 100,
                    ticks_per_step: 1,
                    required_fraction: 1.0,
                    dynamics: ObjectDynamics::FROZEN,
                    zone_dynamics: Vec::new(),
                    exit_region: Aabb::scene(),
                    switches: Vec::new(),
                },
                0,
            )
        };
        let first = |policy: &mut dyn Policy, episode: &Episode| {
            policy.begin_episode(episode, 0);
            let mut actions = vec![Action::Stay; 2];
            policy.act(episode, &mut actions);
            actions
        };
        // Sensor 0 at the centre, sensor 1 on the left already holding a present object, and one object about
        // to enter on the right of sensor 0: the oracle sends sensor 0 to the arrival, the planner (which knows
        // only the present one) sends it left.
        let scene = episode(vec![still(-0.3, 0), still(0.3, 2)]);
        let oracle = first(&mut Oracle::default(), &scene);
        let planner = first(&mut Planner::default(), &scene);
        let mixed = first(&mut MixedTeacher::default(), &scene);
        assert_eq!(oracle[0], Action::Right, "the test's premise: the oracle waits for the arrival");
        assert_ne!(planner[0], Action::Right, "the test's premise: the planner knows nothing of it");
        assert_eq!(mixed[0], oracle[0], "an arrival-bound sensor follows the oracle");
        assert_eq!(mixed[1], planner[1], "a sensor bound to a present object follows the planner");
        // With no arrivals the mixed teacher is the planner.
        let present = episode(vec![still(-0.3, 0), still(0.5, 0)]);
        assert_eq!(first(&mut MixedTeacher::default(), &present), first(&mut Planner::default(), &present));
        // A present object where the oracle and the planner differ: it is right of sensor 0 and coming its way
        // fast. The oracle, which sees it come, stays; the planner, which has seen it at one place only, goes to
        // it; the mixed teacher follows the planner there, since the object is present.
        let coming = ObjectPlan { heading: std::f64::consts::PI, speed: 0.2, moving: true, ..still(0.25, 0) };
        let approach = episode(vec![still(-0.3, 0), coming]);
        let oracle = first(&mut Oracle::default(), &approach);
        let planner = first(&mut Planner::default(), &approach);
        assert_ne!(oracle[0], planner[0], "the test's premise: foresight of a present object's track differs");
        assert_eq!(first(&mut MixedTeacher::default(), &approach)[0], planner[0], "a present object: the planner");
    }

    #[test]
    fn the_oracle_beats_greedy_and_nothing_passes_the_bound() {
        let config = ScenarioConfig::default();
        let (mut oracle_total, mut greedy_total) = (0.0, 0.0);
        for seed in 1..=12 {
            let bound = reachable(&config, seed).unwrap();
            let oracle = run_episode(&config, seed, &mut Oracle::default(), |_, _| {});
            let greedy = run_episode(&config, seed, Baseline::Greedy.build().as_mut(), |_, _| {});
            assert_eq!(bound.appeared, oracle.appeared, "the future read is the episode played");
            for outcome in [oracle, greedy] {
                assert!(outcome.captured <= bound.captured, "seed {seed}: {outcome:?} passes the bound {bound:?}");
            }
            oracle_total += oracle.ratio().unwrap_or(0.0);
            greedy_total += greedy.ratio().unwrap_or(0.0);
        }
        assert!(oracle_total > greedy_total, "foresight helps: {oracle_total} against greedy's {greedy_total}");
    }
}
