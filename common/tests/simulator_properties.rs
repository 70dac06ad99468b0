//! Property tests of the simulator's invariants over random configs, seeds and action sequences.

use proptest::prelude::*;
use vsn_common::config::Span;
use vsn_common::eval::TraceLine;
use vsn_common::sim::{Aabb, ObjectPhase};
use vsn_common::{Action, Episode, ScenarioConfig};

/// Configs across the whole valid space, with short episodes so that many cases run quickly.
fn configs() -> impl Strategy<Value = ScenarioConfig> {
    let span_f = |lo: f64, hi: f64| (lo..hi, lo..hi).prop_map(|(a, b)| Span::new(a.min(b), a.max(b)));
    let span_u = |lo: u32, hi: u32| (lo..=hi, lo..=hi).prop_map(|(a, b)| Span::new(a.min(b), a.max(b)));
    (
        (span_u(1, 5), span_f(0.05, 1.0), span_f(0.05, 1.0), span_f(0.01, 0.3)),
        (span_u(1, 50), span_f(0.0, 1.0), span_f(0.01, 0.2), span_f(0.01, 0.2), span_f(0.001, 0.05)),
        (0.0..1.0f64, 0.0..1.0f64, 0.0..0.2f64, 0.0..0.3f64, 0.0..0.1f64),
        (span_u(1, 30), span_u(1, 4), prop_oneof![Just(1.0), 0.3..1.0f64]),
    )
        .prop_map(|(s, o, d, e)| {
            let mut config = ScenarioConfig::default();
            (config.sensors.count, config.sensors.view_width, config.sensors.view_height, config.sensors.speed) = s;
            let objects = &mut config.objects;
            (objects.count, objects.initial_fraction, objects.width, objects.height, objects.speed) = o;
            (
                objects.stop_probability,
                objects.start_probability,
                objects.reverse_probability,
                objects.max_turn_rate,
                objects.turn_rate_jitter,
            ) = d;
            (config.episode.agent_steps, config.episode.ticks_per_step, config.capture.required_fraction) = e;
            config.validate().expect("the strategy makes valid configs");
            config
        })
}

/// The capture rule, written out again here so that the test does not trust the simulator's own.
fn held(view: &Aabb, object: &Aabb, fraction: f64) -> bool {
    let inside = object.x0 >= view.x0 && object.x1 <= view.x1 && object.y0 >= view.y0 && object.y1 <= view.y1;
    if fraction >= 1.0 {
        return inside;
    }
    let w = (view.x1.min(object.x1) - view.x0.max(object.x0)).max(0.0);
    let h = (view.y1.min(object.y1) - view.y0.max(object.y0)).max(0.0);
    w * h >= fraction * (object.x1 - object.x0) * (object.y1 - object.y0)
}

/// The actions for step `step` of sensor `sensor` under action script `script`.
fn scripted(script: &[u8], step: u32, sensor: usize) -> Action {
    let index = script[(step as usize * 7 + sensor * 3) % script.len()] as usize % Action::COUNT;
    Action::from_index(index).unwrap()
}

/// Runs an episode under an action script, checking per-tick invariants, and returns its trace as JSON lines.
fn run_checked(config: &ScenarioConfig, seed: u64, script: &[u8]) -> Vec<String> {
    let mut episode = Episode::new(config, seed);
    let scene = Aabb::scene();
    let mut trace = Vec::new();
    let mut captured_before: Vec<bool> = episode.objects().iter().map(|o| o.captured).collect();
    let mut reward_total = 0;
    while !episode.is_done() {
        let actions: Vec<Action> =
            (0..episode.sensors().len()).map(|s| scripted(script, episode.agent_step(), s)).collect();
        let step_reward = episode.step_observed(&actions, |episode, report| {
            for sensor in episode.sensors() {
                assert!(scene.contains(&sensor.view), "sensor left the scene: {:?}", sensor.view);
            }
            let mut newly = 0;
            for object in episode.objects() {
                let id = object.id as usize;
                if object.captured && !captured_before[id] {
                    newly += 1;
                    assert_eq!(object.phase, ObjectPhase::Present, "captured while not in the scene");
                    assert!(
                        episode.sensors().iter().any(|s| held(&s.view, &object.bbox, episode.required_fraction())),
                        "object {id} reported captured but no view holds it"
                    );
                }
                assert!(!captured_before[id] || object.captured, "object {id} lost its capture mark");
                captured_before[id] = object.captured;
            }
            for object in episode.visible_objects() {
                let held = episode.sensors().iter().any(|s| held(&s.view, &object.bbox, episode.required_fraction()));
                assert!(!held, "object {} is inside a view but not captured", object.id);
            }
            assert_eq!(report.reward, newly, "reward is not the newly captured count");
            assert!(episode.captured() <= episode.appeared());
            trace.push(serde_json::to_string(&TraceLine::new(episode, "script", report)).unwrap());
        });
        reward_total += step_reward;
        assert_eq!(reward_total, episode.captured(), "rewards add up to the captures");
    }
    trace
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]

    #[test]
    fn invariants_hold_and_the_same_seed_gives_the_same_trace(
        config in configs(),
        seed in any::<u64>(),
        script in prop::collection::vec(any::<u8>(), 1..64),
    ) {
        let first = run_checked(&config, seed, &script);
        let second = run_checked(&config, seed, &script);
        prop_assert_eq!(first, second);
    }

    #[test]
    fn object_traffic_does_not_depend_on_the_sensors(
        config in configs(),
        seed in any::<u64>(),
        script in prop::collection::vec(any::<u8>(), 1..64),
    ) {
        let boxes = |script: &[u8]| {
            let mut episode = Episode::new(&config, seed);
            let mut seen = Vec::new();
            while !episode.is_done() {
                let actions: Vec<Action> =
                    (0..episode.sensors().len()).map(|s| scripted(script, episode.agent_step(), s)).collect();
                episode.step(&actions);
                seen.extend(episode.present_objects().map(|o| (o.id, o.bbox.corners().map(f64::to_bits))));
            }
            seen
        };
        prop_assert_eq!(boxes(&script), boxes(&[0]));
    }
}
