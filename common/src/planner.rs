//! A planner that sees only the present: the oracle's assignment (each sensor to the object it can hold wholly in
//! view soonest, earliest pairs first, [`crate::oracle`]) over tracks it predicts from what a camera sees, the
//! boxes of the objects in the scene now and how far each moved since the last step. It knows nothing of the
//! objects still to enter nor of how the present ones will turn or stop, so it is a policy a camera network
//! could run, like the greedy rule; unlike the greedy rule it aims where an object will be when the view can get
//! there, and pairs sensors with objects by the steps to a hold rather than by distance.
//!
//! The prediction ([`Motion`]): each object keeps moving by its last step's displacement scaled down by a factor
//! `ρ` a step (`Damped`): an object of the default scenario stops after 10 ticks on average and starts again
//! after 25, so a displacement seen now says less of each later step. `Still` (ρ = 0) holds every box where it
//! is; `Constant` (ρ = 1) extrapolates the displacement unchanged.

use crate::oracle::{Assignment, Track};
use crate::policy::Policy;
use crate::sim::{Aabb, Action, Episode, SCENE_HALF};

/// How the planner expects a present object to move on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Motion {
    /// Every box stays where it is.
    Still,
    /// Every box moves on by its last displacement, step after step.
    Constant,
    /// The `k`-th step ahead moves by the last displacement times `ρ^k`, ρ in (0, 1).
    Damped(f64),
}

impl Motion {
    /// The damping factor ρ of the prediction.
    fn rho(self) -> f64 {
        match self {
            Motion::Still => 0.0,
            Motion::Constant => 1.0,
            Motion::Damped(rho) => rho,
        }
    }
}

/// Steps ahead the planner predicts; the oracle's horizon, since a hold further ahead is not worth planning for
/// on a prediction.
pub const PLANNER_HORIZON: usize = 40;

/// The planner that sees only the present (module docs). `planner` on the command line.
#[derive(Debug, Clone)]
pub struct Planner {
    motion: Motion,
    /// Each object's box at the last step it was seen, with that step.
    seen: Vec<Option<(u32, Aabb)>>,
    /// This step's predicted tracks, by object id.
    tracks: Vec<(usize, Track)>,
    /// Tracks of earlier steps, their buffers reused.
    spare: Vec<Track>,
    assignment: Assignment,
}

impl Default for Planner {
    fn default() -> Self {
        Self::new(DEFAULT_MOTION)
    }
}

/// The prediction of the shipped planner (BENCHMARKS.md compares them).
pub const DEFAULT_MOTION: Motion = Motion::Damped(0.8);

impl Planner {
    /// A planner predicting with `motion`.
    pub fn new(motion: Motion) -> Self {
        Self { motion, seen: Vec::new(), tracks: Vec::new(), spare: Vec::new(), assignment: Assignment::default() }
    }

    /// The predicted track of a box that moved by `(dx, dy)` in the last step, from step `now`: one box a step,
    /// until it has left the scene or the horizon ends.
    fn predict(&self, bbox: Aabb, (dx, dy): (f64, f64), now: usize, track: &mut Track) {
        track.first_step = now;
        let rho = self.motion.rho();
        let (mut x, mut y, mut scale) = (0.0, 0.0, 1.0);
        let mut steps = 0;
        while steps < PLANNER_HORIZON {
            scale *= rho;
            x += dx * scale;
            y += dy * scale;
            let ahead = bbox.translated(x, y);
            let (cx, cy) = ahead.centre();
            if cx.abs() > SCENE_HALF || cy.abs() > SCENE_HALF {
                break;
            }
            // The step's box list is reused from the last prediction where there was one.
            match track.steps.get_mut(steps) {
                Some(boxes) => {
                    boxes.clear();
                    boxes.push(ahead);
                }
                None => track.steps.push(vec![ahead]),
            }
            steps += 1;
        }
        track.steps.truncate(steps);
    }
}

impl Policy for Planner {
    fn begin_episode(&mut self, episode: &Episode, _seed: u64) {
        self.seen.clear();
        self.seen.resize(episode.objects().len(), None);
    }

    fn act(&mut self, episode: &Episode, actions: &mut [Action]) {
        if self.seen.len() != episode.objects().len() {
            self.begin_episode(episode, 0);
        }
        let now = episode.agent_step();
        self.spare.extend(self.tracks.drain(..).map(|(_, track)| track));
        for object in episode.visible_objects() {
            let id = object.id as usize;
            let moved = match self.seen[id] {
                Some((step, last)) if step + 1 == now => {
                    let ((x0, y0), (x1, y1)) = (last.centre(), object.bbox.centre());
                    (x1 - x0, y1 - y0)
                }
                _ => (0.0, 0.0),
            };
            self.seen[id] = Some((now, object.bbox));
            let mut track = self.spare.pop().unwrap_or_default();
            self.predict(object.bbox, moved, now as usize, &mut track);
            self.tracks.push((id, track));
        }
        let tracks = self.tracks.iter().map(|(id, track)| (*id, track));
        self.assignment.assign(episode.sensors(), tracks, now as usize, PLANNER_HORIZON, actions);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::oracle::{Foresight, Oracle};
    use crate::sim::{EpisodeLayout, ObjectDynamics, ObjectPlan, Sensor};

    #[test]
    fn a_still_box_is_predicted_where_it_is_and_a_moving_one_ahead() {
        let planner = Planner::new(Motion::Constant);
        let bbox = Aabb::centred(0.0, 0.0, 0.05, 0.05);
        let mut track = Track::default();
        planner.predict(bbox, (0.1, 0.0), 3, &mut track);
        assert_eq!(track.first_step, 3);
        let centres: Vec<f64> = track.steps.iter().map(|boxes| boxes[0].centre().0).collect();
        assert_eq!(centres.len(), 10, "leaves the scene after its 10th step: {centres:?}");
        assert!((centres[0] - 0.1).abs() < 1e-12 && (centres[9] - 1.0).abs() < 1e-9, "{centres:?}");
        let mut still = track.clone();
        Planner::new(Motion::Still).predict(bbox, (0.1, 0.0), 0, &mut still);
        assert_eq!(still.steps.len(), PLANNER_HORIZON);
        assert!(still.steps.iter().all(|boxes| boxes == &[bbox]));
    }

    fn still_objects(objects: &[(f64, f64, u64)]) -> Episode {
        let layout = EpisodeLayout {
            sensors: vec![Sensor { view: Aabb::centred(0.0, 0.0, 0.2, 0.2), speed: 0.1 }],
            objects: objects
                .iter()
                .map(|&(x, y, entry_tick)| ObjectPlan {
                    bbox: Aabb::centred(x, y, 0.05, 0.05),
                    entry_tick,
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

    fn first_actions(policy: &mut dyn Policy, episode: &Episode) -> Vec<Action> {
        policy.begin_episode(episode, 0);
        let mut actions = vec![Action::Stay; episode.sensors().len()];
        policy.act(episode, &mut actions);
        actions
    }

    #[test]
    fn the_planner_heads_for_the_object_it_can_hold_soonest() {
        // A near object to the left and a farther one to the right, both still.
        let episode = still_objects(&[(-0.3, 0.0, 0), (0.6, 0.0, 0)]);
        assert_eq!(first_actions(&mut Planner::default(), &episode), [Action::Left]);
    }

    #[test]
    fn the_planner_never_reads_the_future() {
        // The same present, and an object about to enter on the right in one of them: the oracle turns towards
        // the arrival, the planner does not know of it.
        let present = (-0.5, 0.0, 0);
        let arrival = (0.3, 0.0, 2);
        let alone = still_objects(&[present]);
        let with_arrival = still_objects(&[present, arrival]);
        assert_eq!(first_actions(&mut Oracle::default(), &alone), [Action::Left]);
        assert_eq!(first_actions(&mut Oracle::default(), &with_arrival), [Action::Right], "the test's premise");
        for episode in [&alone, &with_arrival] {
            assert_eq!(first_actions(&mut Planner::default(), episode), [Action::Left]);
            let mut present_only = Oracle::with_foresight(Foresight::PresentObjects);
            assert_eq!(first_actions(&mut present_only, episode), [Action::Left], "knows the present objects only");
        }
    }
}
