use super::*;
use crate::config::ScenarioConfig;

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
