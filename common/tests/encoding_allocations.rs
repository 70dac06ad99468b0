//! Encoding in the steady state allocates nothing: once a batch's buffers have grown, stepping, recording history
//! and re-encoding reuse them. Counted with a global allocator of this test binary alone, on the test's own thread
//! only (libtest's threads may allocate meanwhile, more often on a loaded machine).
#![allow(unsafe_code)] // A counting global allocator must implement the unsafe `GlobalAlloc` trait.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicUsize, Ordering};

use vsn_common::config::Span;
use vsn_common::observe::{ObservationHistory, RelationBatch};
use vsn_common::{Action, Episode, ScenarioConfig};

struct CountingAllocator;

static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

thread_local! {
    /// Whether this thread's allocations are counted.
    static COUNTING: Cell<bool> = const { Cell::new(false) };
}

/// Counts one allocation if the calling thread is counting.
fn count() {
    if COUNTING.try_with(Cell::get).unwrap_or(false) {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
    }
}

// SAFETY: every call is forwarded unchanged to the system allocator; the counter has no effect on memory.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count();
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count();
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

#[test]
fn steady_state_step_and_encode_allocate_nothing() {
    let mut config = ScenarioConfig::default();
    config.sensors.count = Span::fixed(5);
    config.objects.count = Span::fixed(50);
    config.objects.initial_fraction = Span::fixed(1.0);
    config.episode.agent_steps = Span::fixed(400);
    let mut episodes: Vec<Episode> = (0..4).map(|seed| Episode::new(&config, seed)).collect();
    let mut histories: Vec<ObservationHistory> = episodes.iter().map(ObservationHistory::new).collect();
    let mut batch = RelationBatch::new();
    let actions = [Action::Up, Action::Left, Action::Down, Action::Right, Action::Stay];
    let mut encode_all = |episodes: &mut [Episode], histories: &mut [ObservationHistory]| {
        batch.clear();
        for (episode, history) in episodes.iter_mut().zip(histories.iter_mut()) {
            episode.step(&actions);
            history.record(episode);
            batch.push_environment(episode, history, 0..5);
        }
        batch.rows()
    };
    // The first batch is the largest: later steps only lose objects to captures and borders.
    let first_rows = encode_all(&mut episodes, &mut histories);
    assert!(first_rows > 1000, "the scene has many relations: {first_rows}");
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    COUNTING.with(|counting| counting.set(true));
    for _ in 0..100 {
        encode_all(&mut episodes, &mut histories);
    }
    COUNTING.with(|counting| counting.set(false));
    let allocated = ALLOCATIONS.load(Ordering::Relaxed) - before;
    assert_eq!(allocated, 0, "steady-state encoding allocated {allocated} times");
}
