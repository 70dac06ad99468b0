//! Hand-made policies: the paper's baselines and a greedy rule.
//!
//! - `random`: each sensor draws uniformly from the 5 actions.
//! - `random-no-stay`: each sensor draws uniformly from the 4 moves.
//! - `lawn-mower`: each sensor sweeps the scene in vertical columns. It moves up (or down) until its view touches
//!   the top (or bottom), then takes one sideways step and turns round. It starts going up, sideways towards the
//!   farther side of the scene, and turns sideways too when a side step would leave the scene.
//! - `greedy`: each sensor heads for the nearest uncaptured object that no other sensor is heading for. The rule:
//!   take every (sensor, visible object) pair ordered by centre-to-centre distance (ties by sensor index, then
//!   object id) and assign greedily, each sensor and each object at most once. A sensor left without an object
//!   (more sensors than objects) heads for its nearest visible object; with none visible it stays. A sensor moves
//!   along the axis on which its target's centre is farther from its view's centre, towards it; when the target's
//!   centre is within half a step on both axes it stays, since any move would overshoot.

use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64Mcg;

use crate::sim::{Action, Episode};

/// A controller for every sensor of an episode.
pub trait Policy: Send {
    /// Prepares for a new episode; `seed` drives any randomness of the policy.
    fn begin_episode(&mut self, episode: &Episode, seed: u64);
    /// Writes one action per sensor into `actions` (as long as [`Episode::sensors`]).
    fn act(&mut self, episode: &Episode, actions: &mut [Action]);
}

/// The hand-made policies, by their command-line names.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Baseline {
    /// Uniform over the 5 actions.
    Random,
    /// Uniform over the 4 moves.
    RandomNoStay,
    /// Column sweeps.
    LawnMower,
    /// Nearest unclaimed object.
    Greedy,
}

impl Baseline {
    /// Every baseline, in table order.
    pub const ALL: [Baseline; 4] = [Baseline::Random, Baseline::RandomNoStay, Baseline::LawnMower, Baseline::Greedy];

    /// The name used on the command line and in tables.
    pub fn name(self) -> &'static str {
        match self {
            Baseline::Random => "random",
            Baseline::RandomNoStay => "random-no-stay",
            Baseline::LawnMower => "lawn-mower",
            Baseline::Greedy => "greedy",
        }
    }

    /// The baseline with this name.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|b| b.name() == name)
    }

    /// A fresh controller.
    pub fn build(self) -> Box<dyn Policy> {
        match self {
            Baseline::Random => Box::new(RandomPolicy::new(&Action::ALL)),
            Baseline::RandomNoStay => Box::new(RandomPolicy::new(&Action::MOVES)),
            Baseline::LawnMower => Box::new(LawnMower::default()),
            Baseline::Greedy => Box::new(Greedy::default()),
        }
    }
}

/// Uniform choice from a fixed set of actions.
#[derive(Debug, Clone)]
pub struct RandomPolicy {
    choices: Vec<Action>,
    rng: Pcg64Mcg,
}

impl RandomPolicy {
    /// Draws uniformly from `choices`.
    pub fn new(choices: &[Action]) -> Self {
        assert!(!choices.is_empty(), "a random policy needs at least one action");
        Self { choices: choices.to_vec(), rng: Pcg64Mcg::seed_from_u64(0) }
    }
}

impl Policy for RandomPolicy {
    fn begin_episode(&mut self, _episode: &Episode, seed: u64) {
        self.rng = Pcg64Mcg::seed_from_u64(seed);
    }

    fn act(&mut self, _episode: &Episode, actions: &mut [Action]) {
        for action in actions {
            *action = self.choices[self.rng.random_range(0..self.choices.len())];
        }
    }
}

#[derive(Debug, Clone, Copy)]
struct SweepState {
    vertical: Action,
    sideways: Action,
}

/// Column sweeps, one state per sensor.
#[derive(Debug, Clone, Default)]
pub struct LawnMower {
    states: Vec<SweepState>,
}

/// Slack for "the view touches the edge", well below any step.
const EDGE_SLACK: f64 = 1e-9;

impl Policy for LawnMower {
    fn begin_episode(&mut self, episode: &Episode, _seed: u64) {
        self.states.clear();
        self.states.extend(episode.sensors().iter().map(|s| SweepState {
            vertical: Action::Up,
            sideways: if s.view.centre().0 <= 0.0 { Action::Right } else { Action::Left },
        }));
    }

    fn act(&mut self, episode: &Episode, actions: &mut [Action]) {
        for ((state, sensor), action) in self.states.iter_mut().zip(episode.sensors()).zip(actions) {
            let view = sensor.view;
            let at_end = match state.vertical {
                Action::Up => view.y1 >= 1.0 - EDGE_SLACK,
                _ => view.y0 <= -1.0 + EDGE_SLACK,
            };
            if !at_end {
                *action = state.vertical;
                continue;
            }
            let blocked = match state.sideways {
                Action::Right => view.x1 >= 1.0 - EDGE_SLACK,
                _ => view.x0 <= -1.0 + EDGE_SLACK,
            };
            if blocked {
                state.sideways = if state.sideways == Action::Right { Action::Left } else { Action::Right };
            }
            *action = state.sideways;
            state.vertical = if state.vertical == Action::Up { Action::Down } else { Action::Up };
        }
    }
}

/// Nearest unclaimed object, by greedy matching on distance.
#[derive(Debug, Clone, Default)]
pub struct Greedy {
    pairs: Vec<(f64, usize, u32)>,
    targets: Vec<Option<(f64, f64)>>,
    claimed: Vec<bool>,
}

impl Policy for Greedy {
    fn begin_episode(&mut self, episode: &Episode, _seed: u64) {
        self.claimed.clear();
        self.claimed.resize(episode.objects().len(), false);
    }

    fn act(&mut self, episode: &Episode, actions: &mut [Action]) {
        let sensors = episode.sensors();
        self.pairs.clear();
        for (index, sensor) in sensors.iter().enumerate() {
            let (sx, sy) = sensor.view.centre();
            for object in episode.visible_objects() {
                let (ox, oy) = object.bbox.centre();
                self.pairs.push(((ox - sx).hypot(oy - sy), index, object.id));
            }
        }
        self.pairs.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
        self.targets.clear();
        self.targets.resize(sensors.len(), None);
        self.claimed.iter_mut().for_each(|c| *c = false);
        let objects = episode.objects();
        for &(_, sensor, id) in &self.pairs {
            if self.targets[sensor].is_none() && !self.claimed[id as usize] {
                self.claimed[id as usize] = true;
                self.targets[sensor] = Some(objects[id as usize].bbox.centre());
            }
        }
        // Sensors left over take their nearest object; pairs are sorted, so the first pair of a sensor is it.
        for &(_, sensor, id) in &self.pairs {
            if self.targets[sensor].is_none() {
                self.targets[sensor] = Some(objects[id as usize].bbox.centre());
            }
        }
        for ((sensor, target), action) in sensors.iter().zip(&self.targets).zip(actions) {
            *action = match *target {
                None => Action::Stay,
                Some((tx, ty)) => {
                    let (sx, sy) = sensor.view.centre();
                    let (dx, dy) = (tx - sx, ty - sy);
                    let half_step = sensor.speed / 2.0;
                    if dx.abs() <= half_step && dy.abs() <= half_step {
                        Action::Stay
                    } else if dx.abs() >= dy.abs() {
                        if dx > 0.0 { Action::Right } else { Action::Left }
                    } else if dy > 0.0 {
                        Action::Up
                    } else {
                        Action::Down
                    }
                }
            };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::{Aabb, EpisodeLayout, ObjectDynamics, ObjectPlan, Sensor};

    fn scene(sensors: &[(f64, f64)], objects: &[(f64, f64)]) -> Episode {
        let layout = EpisodeLayout {
            sensors: sensors.iter().map(|&(x, y)| Sensor { view: Aabb::centred(x, y, 0.2, 0.2), speed: 0.1 }).collect(),
            objects: objects
                .iter()
                .map(|&(x, y)| ObjectPlan {
                    bbox: Aabb::centred(x, y, 0.05, 0.05),
                    entry_tick: 0,
                    heading: 0.0,
                    speed: 0.0,
                    moving: false,
                    class: 0,
                })
                .collect(),
            agent_steps: 100,
            ticks_per_step: 1,
            required_fraction: 1.0,
            dynamics: ObjectDynamics::FROZEN,
            zone_dynamics: Vec::new(),
            exit_region: Aabb::scene(),
            switches: Vec::new(),
        };
        Episode::from_layout(layout, 0)
    }

    fn act(policy: &mut dyn Policy, episode: &Episode) -> Vec<Action> {
        let mut actions = vec![Action::Stay; episode.sensors().len()];
        policy.act(episode, &mut actions);
        actions
    }

    #[test]
    fn greedy_splits_two_sensors_over_two_objects() {
        // Both sensors are nearest the left object; the matching sends the nearer one left, the other right.
        let episode = scene(&[(-0.2, 0.0), (0.0, 0.0)], &[(-0.5, 0.0), (0.6, 0.0)]);
        let mut greedy = Greedy::default();
        greedy.begin_episode(&episode, 0);
        assert_eq!(act(&mut greedy, &episode), vec![Action::Left, Action::Right]);
    }

    #[test]
    fn greedy_moves_along_the_longer_axis_and_stays_on_target() {
        let episode = scene(&[(0.0, 0.0), (0.5, 0.5)], &[(0.1, -0.5), (0.52, 0.48)]);
        let mut greedy = Greedy::default();
        greedy.begin_episode(&episode, 0);
        assert_eq!(act(&mut greedy, &episode), vec![Action::Down, Action::Stay]);
    }

    #[test]
    fn lawn_mower_sweeps_columns() {
        let mut episode = scene(&[(-0.9, 0.75)], &[]);
        let mut mower = LawnMower::default();
        mower.begin_episode(&episode, 0);
        let mut taken = Vec::new();
        for _ in 0..4 {
            let actions = act(&mut mower, &episode);
            taken.push(actions[0]);
            episode.step(&actions);
        }
        // Up to the top (0.85 + 0.1 → 0.95, then clamped to 1.0), one step right, then down.
        assert_eq!(taken, vec![Action::Up, Action::Up, Action::Right, Action::Down]);
    }

    #[test]
    fn random_policies_draw_from_their_sets_and_repeat_by_seed() {
        let episode = scene(&[(0.0, 0.0); 3], &[]);
        let mut policy = Baseline::RandomNoStay.build();
        let mut draws = |seed| {
            policy.begin_episode(&episode, seed);
            (0..50).flat_map(|_| act(policy.as_mut(), &episode)).collect::<Vec<_>>()
        };
        let first = draws(5);
        assert!(!first.contains(&Action::Stay));
        assert_eq!(first, draws(5));
        assert_ne!(first, draws(6));
    }
}
