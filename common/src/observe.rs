//! The observation and relation encoding of the paper's section 4.3.
//!
//! Each entity (every sensor, every visible object) is a 5-d frame: centre x and y in [-1, 1], width and height
//! as fractions of the scene's side in [0, 1], and a type value ([`SENSOR_TYPE`] or [`OBJECT_TYPE`]). The last 4
//! agent steps' frames, oldest first, make the entity's 20-d vector. An entity seen for the first time repeats
//! its first frame in all 4 slots, as every entity does at the start of an episode.
//!
//! A relation is an ordered pair (i, j), i ≠ j, of visible entities of which at least one is a sensor, joined with
//! the controlled sensor's vector: `[e_i (20), e_j (20), e_controlled (20)]`, 60 values. Entities are ordered
//! sensors first (in sensor order), then visible objects (in arrival order); pairs run i-major over that order.
//!
//! A [`RelationBatch`] holds the relations of many (environment, controlled sensor) segments as one flat row-major
//! `[rows × 60]` f32 matrix plus the segment of each row, so a model takes them all in one matrix product and sums
//! each segment with one index-add. Its buffers are reused: once they have grown, encoding allocates nothing.

use crate::sim::{Aabb, Episode, SCENE_SIDE};

/// Values per entity frame.
pub const FRAME_DIM: usize = 5;
/// Frames stacked per entity.
pub const HISTORY_LEN: usize = 4;
/// Values per entity vector.
pub const ENTITY_DIM: usize = FRAME_DIM * HISTORY_LEN;
/// Values per relation row: two entities and the controlled sensor.
pub const RELATION_DIM: usize = 3 * ENTITY_DIM;
/// Type value of a sensor.
pub const SENSOR_TYPE: f32 = 1.0;
/// Type value of an object.
pub const OBJECT_TYPE: f32 = -1.0;

/// One entity's stacked history, oldest frame first.
pub type EntityVector = [f32; ENTITY_DIM];

/// The 5-d frame of a box.
pub fn frame(bbox: &Aabb, type_value: f32) -> [f32; FRAME_DIM] {
    let (cx, cy) = bbox.centre();
    [cx as f32, cy as f32, (bbox.width() / SCENE_SIDE) as f32, (bbox.height() / SCENE_SIDE) as f32, type_value]
}

fn push_frame(vector: &mut EntityVector, new: [f32; FRAME_DIM]) {
    vector.copy_within(FRAME_DIM.., 0);
    vector[ENTITY_DIM - FRAME_DIM..].copy_from_slice(&new);
}

fn repeated(new: [f32; FRAME_DIM]) -> EntityVector {
    let mut vector = [0.0; ENTITY_DIM];
    for chunk in vector.chunks_exact_mut(FRAME_DIM) {
        chunk.copy_from_slice(&new);
    }
    vector
}

/// The last 4 frames of every entity of one episode. Call [`ObservationHistory::record`] once after each agent
/// step.
#[derive(Debug, Clone)]
pub struct ObservationHistory {
    sensors: Vec<EntityVector>,
    objects: Vec<EntityVector>,
    seen: Vec<bool>,
}

impl ObservationHistory {
    /// The history at the start of an episode: every entity's first frame, repeated.
    pub fn new(episode: &Episode) -> Self {
        let mut history = Self { sensors: Vec::new(), objects: Vec::new(), seen: Vec::new() };
        history.reset(episode);
        history
    }

    /// Starts over for a new episode, reusing the buffers.
    pub fn reset(&mut self, episode: &Episode) {
        self.sensors.clear();
        self.sensors.extend(episode.sensors().iter().map(|s| repeated(frame(&s.view, SENSOR_TYPE))));
        self.objects.clear();
        self.objects.resize(episode.objects().len(), [0.0; ENTITY_DIM]);
        self.seen.clear();
        self.seen.resize(episode.objects().len(), false);
        self.record_objects(episode);
    }

    /// Adds the scene's current frame for every entity.
    pub fn record(&mut self, episode: &Episode) {
        for (vector, sensor) in self.sensors.iter_mut().zip(episode.sensors()) {
            push_frame(vector, frame(&sensor.view, SENSOR_TYPE));
        }
        self.record_objects(episode);
    }

    fn record_objects(&mut self, episode: &Episode) {
        for object in episode.visible_objects() {
            let id = object.id as usize;
            let new = frame(&object.bbox, OBJECT_TYPE);
            if self.seen[id] {
                push_frame(&mut self.objects[id], new);
            } else {
                self.objects[id] = repeated(new);
                self.seen[id] = true;
            }
        }
    }

    /// Sensor `index`'s vector.
    pub fn sensor(&self, index: usize) -> &EntityVector {
        &self.sensors[index]
    }

    /// Object `id`'s vector; meaningful while it is visible.
    pub fn object(&self, id: u32) -> &EntityVector {
        &self.objects[id as usize]
    }
}

/// Relation rows of many segments, with the segment of each row.
#[derive(Debug, Clone, Default)]
pub struct RelationBatch {
    features: Vec<f32>,
    row_segments: Vec<u32>,
    segment_starts: Vec<u32>,
    /// Scratch: the visible entities of the environment being encoded.
    entities: Vec<EntityVector>,
}

impl RelationBatch {
    /// An empty batch.
    pub fn new() -> Self {
        Self::default()
    }

    /// Empties the batch and keeps its buffers.
    pub fn clear(&mut self) {
        self.features.clear();
        self.row_segments.clear();
        self.segment_starts.clear();
    }

    /// Appends one segment per sensor index in `controlled` for this environment; returns the index of the first
    /// segment added. Segments are numbered in order of addition across the whole batch.
    pub fn push_environment(
        &mut self,
        episode: &Episode,
        history: &ObservationHistory,
        controlled: impl IntoIterator<Item = usize>,
    ) -> usize {
        let sensor_count = episode.sensors().len();
        self.entities.clear();
        self.entities.extend((0..sensor_count).map(|i| *history.sensor(i)));
        self.entities.extend(episode.visible_objects().map(|o| *history.object(o.id)));
        self.push_segments(sensor_count, controlled)
    }

    /// [`RelationBatch::push_environment`] from the entity vectors themselves (the first `sensor_count` of them
    /// the sensors'), as an observation holds them.
    pub fn push_entities(
        &mut self,
        entities: &[EntityVector],
        sensor_count: usize,
        controlled: impl IntoIterator<Item = usize>,
    ) -> usize {
        assert!(sensor_count <= entities.len(), "{sensor_count} sensors among {} entities", entities.len());
        self.entities.clear();
        self.entities.extend_from_slice(entities);
        self.push_segments(sensor_count, controlled)
    }

    fn push_segments(&mut self, sensor_count: usize, controlled: impl IntoIterator<Item = usize>) -> usize {
        let first = self.segment_starts.len();
        for sensor in controlled {
            assert!(sensor < sensor_count, "controlled sensor {sensor} of {sensor_count}");
            self.push_segment(sensor_count, sensor);
        }
        first
    }

    fn push_segment(&mut self, sensor_count: usize, controlled: usize) {
        let segment = u32::try_from(self.segment_starts.len()).expect("fewer than 2^32 segments");
        self.segment_starts.push(u32::try_from(self.row_segments.len()).expect("fewer than 2^32 rows"));
        let entities = &self.entities;
        let condition = &entities[controlled];
        let n = entities.len();
        let rows = relation_count(sensor_count, n - sensor_count);
        self.features.reserve(rows * RELATION_DIM);
        for i in 0..n {
            for j in 0..n {
                if i == j || (i >= sensor_count && j >= sensor_count) {
                    continue;
                }
                self.features.extend_from_slice(&entities[i]);
                self.features.extend_from_slice(&entities[j]);
                self.features.extend_from_slice(condition);
            }
        }
        self.row_segments.resize(self.row_segments.len() + rows, segment);
    }

    /// The relation rows, row-major, [`RELATION_DIM`] values a row.
    pub fn features(&self) -> &[f32] {
        &self.features
    }

    /// Rows in the batch.
    pub fn rows(&self) -> usize {
        self.row_segments.len()
    }

    /// The segment of each row, non-decreasing.
    pub fn row_segments(&self) -> &[u32] {
        &self.row_segments
    }

    /// Segments in the batch, empty ones included (a lone sensor with nothing in view has no relations).
    pub fn segments(&self) -> usize {
        self.segment_starts.len()
    }

    /// The rows of segment `index`.
    pub fn segment_rows(&self, index: usize) -> std::ops::Range<usize> {
        let start = self.segment_starts[index] as usize;
        let end = self.segment_starts.get(index + 1).map_or(self.rows(), |&s| s as usize);
        start..end
    }

    /// The 60 values of row `row`.
    pub fn row(&self, row: usize) -> &[f32] {
        &self.features[row * RELATION_DIM..(row + 1) * RELATION_DIM]
    }
}

/// The entity pairs `(i, j)` of a segment's rows, in row order: entities are numbered sensors first, then the
/// visible objects in [`Episode::visible_objects`] order.
pub fn relation_pairs(sensors: usize, objects: usize) -> impl Iterator<Item = (usize, usize)> {
    let n = sensors + objects;
    (0..n).flat_map(move |i| (0..n).map(move |j| (i, j))).filter(move |&(i, j)| i != j && (i < sensors || j < sensors))
}

/// Ordered pairs of distinct entities, at least one a sensor, among `sensors` sensors and `objects` objects.
pub fn relation_count(sensors: usize, objects: usize) -> usize {
    let n = sensors + objects;
    n * n.saturating_sub(1) - objects * objects.saturating_sub(1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn relation_count_matches_the_paper_shapes() {
        assert_eq!(relation_count(1, 0), 0);
        assert_eq!(relation_count(1, 1), 2);
        assert_eq!(relation_count(2, 0), 2);
        assert_eq!(relation_count(5, 50), 520);
    }

    #[test]
    fn relation_pairs_follow_the_row_order() {
        for (sensors, objects) in [(1, 0), (1, 3), (3, 4), (5, 2)] {
            let pairs: Vec<_> = relation_pairs(sensors, objects).collect();
            assert_eq!(pairs.len(), relation_count(sensors, objects));
            assert!(pairs.windows(2).all(|w| w[0] < w[1]), "i-major, then j");
            assert!(pairs.iter().all(|&(i, j)| i != j && (i < sensors || j < sensors)));
        }
    }
}
