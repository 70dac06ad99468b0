//! The observation and relation encoding, checked on hand-made scenes.

use vsn_common::observe::{
    ENTITY_DIM, FRAME_DIM, OBJECT_TYPE, ObservationHistory, RELATION_DIM, RelationBatch, SENSOR_TYPE, relation_count,
};
use vsn_common::sim::{Aabb, EpisodeLayout, ObjectDynamics, ObjectPlan, Sensor};
use vsn_common::{Action, Episode};

fn object(cx: f64, cy: f64, entry_tick: u64) -> ObjectPlan {
    ObjectPlan { bbox: Aabb::centred(cx, cy, 0.1, 0.2), entry_tick, heading: 0.0, speed: 0.0, moving: false, class: 0 }
}

/// Two sensors (0.4 × 0.4 views, speed 0.1) and three still objects; object 2 enters at tick 2.
fn scene() -> Episode {
    Episode::from_layout(
        EpisodeLayout {
            sensors: vec![
                Sensor { view: Aabb::centred(-0.5, -0.5, 0.4, 0.4), speed: 0.1 },
                Sensor { view: Aabb::centred(0.5, 0.5, 0.4, 0.4), speed: 0.1 },
            ],
            objects: vec![object(0.0, 0.0, 0), object(-0.8, 0.8, 0), object(0.9, -0.1, 2)],
            agent_steps: 20,
            ticks_per_step: 1,
            required_fraction: 1.0,
            dynamics: ObjectDynamics::FROZEN,
            zone_dynamics: Vec::new(),
            exit_region: Aabb::scene(),
            switches: Vec::new(),
        },
        0,
    )
}

fn frames(vector: &[f32]) -> Vec<&[f32]> {
    vector.chunks_exact(FRAME_DIM).collect()
}

#[test]
fn entity_vectors_hold_the_normalised_box_and_type_repeated_at_the_start() {
    let episode = scene();
    let history = ObservationHistory::new(&episode);
    let sensor = history.sensor(0);
    assert_eq!(sensor.len(), ENTITY_DIM);
    // Centre in scene coordinates, size as a fraction of the scene side (2 units).
    for frame in frames(sensor) {
        assert_eq!(frame, [-0.5, -0.5, 0.2, 0.2, SENSOR_TYPE]);
    }
    for frame in frames(history.object(1)) {
        assert_eq!(frame, [-0.8, 0.8, 0.05, 0.1, OBJECT_TYPE]);
    }
}

#[test]
fn history_stacks_the_last_four_steps_oldest_first() {
    let mut episode = scene();
    let mut history = ObservationHistory::new(&episode);
    for _ in 0..5 {
        episode.step(&[Action::Right, Action::Stay]);
        history.record(&episode);
    }
    // After 5 right steps of 0.1 the sensor centre is at x = 0; the last 4 frames are x = -0.3 … 0.0.
    let xs: Vec<f32> = frames(history.sensor(0)).iter().map(|f| f[0]).collect();
    assert_eq!(xs.len(), 4);
    for (x, want) in xs.iter().zip([-0.3f32, -0.2, -0.1, 0.0]) {
        assert!((x - want).abs() < 1e-6, "{xs:?}");
    }
    // Object 2 entered at tick 2, in the third step: its first frame was repeated, then held (it is still).
    for frame in frames(history.object(2)) {
        assert_eq!(frame, [0.9, -0.1, 0.05, 0.1, OBJECT_TYPE]);
    }
}

#[test]
fn relations_are_the_sensor_pairs_conditioned_on_the_controlled_sensor() {
    let episode = scene();
    let history = ObservationHistory::new(&episode);
    let mut batch = RelationBatch::new();
    assert_eq!(batch.push_environment(&episode, &history, [1, 0]), 0);
    // Entities: s0, s1, o0, o1 (o2 has not entered). Ordered pairs with a sensor: 4·3 − 2·1 = 10 per segment.
    assert_eq!(relation_count(2, 2), 10);
    assert_eq!(batch.segments(), 2);
    assert_eq!(batch.rows(), 20);
    assert_eq!(batch.features().len(), 20 * RELATION_DIM);
    assert_eq!(batch.segment_rows(0), 0..10);
    assert_eq!(batch.segment_rows(1), 10..20);
    assert_eq!(&batch.row_segments()[8..12], &[0, 0, 1, 1]);

    let (s0, s1, o0, o1) = (history.sensor(0), history.sensor(1), history.object(0), history.object(1));
    let pairs: [(&[f32; ENTITY_DIM], &[f32; ENTITY_DIM]); 10] =
        [(s0, s1), (s0, o0), (s0, o1), (s1, s0), (s1, o0), (s1, o1), (o0, s0), (o0, s1), (o1, s0), (o1, s1)];
    for (segment, condition) in [(0, s1), (1, s0)] {
        for (k, (left, right)) in pairs.iter().enumerate() {
            let row = batch.row(batch.segment_rows(segment).start + k);
            assert_eq!(&row[..ENTITY_DIM], *left, "segment {segment} row {k}: first entity");
            assert_eq!(&row[ENTITY_DIM..2 * ENTITY_DIM], *right, "segment {segment} row {k}: second entity");
            assert_eq!(&row[2 * ENTITY_DIM..], condition, "segment {segment} row {k}: condition");
        }
    }
}

#[test]
fn captured_objects_are_hidden_and_batches_span_environments() {
    let mut captured = scene();
    // Sensor 0 moves onto object 0 at the centre: 5 steps right and 5 up bring its view's centre to (0, 0).
    for _ in 0..5 {
        captured.step(&[Action::Right, Action::Stay]);
        captured.step(&[Action::Up, Action::Stay]);
    }
    assert!(captured.objects()[0].captured);
    let fresh = scene();

    let mut batch = RelationBatch::new();
    let captured_history = ObservationHistory::new(&captured);
    let fresh_history = ObservationHistory::new(&fresh);
    assert_eq!(batch.push_environment(&captured, &captured_history, [0]), 0);
    assert_eq!(batch.push_environment(&fresh, &fresh_history, [0, 1]), 1);
    // Captured: s0, s1, o1, o2 visible (o0 captured, o2 entered) → 10 rows; fresh: 10 rows per segment.
    assert_eq!(batch.segments(), 3);
    assert_eq!(batch.segment_rows(0), 0..10);
    assert_eq!(batch.segment_rows(2), 20..30);
    let hidden = captured_history.object(0);
    for row in batch.segment_rows(0) {
        assert_ne!(&batch.row(row)[..ENTITY_DIM], hidden);
        assert_ne!(&batch.row(row)[ENTITY_DIM..2 * ENTITY_DIM], hidden);
    }
}

#[test]
fn a_lone_sensor_with_nothing_in_view_is_an_empty_segment() {
    let episode = Episode::from_layout(
        EpisodeLayout {
            sensors: vec![Sensor { view: Aabb::centred(0.0, 0.0, 0.4, 0.4), speed: 0.1 }],
            objects: vec![],
            agent_steps: 1,
            ticks_per_step: 1,
            required_fraction: 1.0,
            dynamics: ObjectDynamics::FROZEN,
            zone_dynamics: Vec::new(),
            exit_region: Aabb::scene(),
            switches: Vec::new(),
        },
        0,
    );
    let history = ObservationHistory::new(&episode);
    let mut batch = RelationBatch::new();
    batch.push_environment(&episode, &history, [0]);
    assert_eq!((batch.segments(), batch.rows()), (1, 0));
    assert_eq!(batch.segment_rows(0), 0..0);
}
