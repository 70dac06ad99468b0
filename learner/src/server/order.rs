//! The reproducible mode's order (`--reproducible`): pushes are taken round-robin over a fixed set of actor
//! slots, slot 0's first push, slot 1's first, …, then slot 0's second, whatever order they arrive in, and each
//! round (one push per slot) is applied as one update, the mean of its gradients summed in slot order.
//!
//! Each slot's actor computes its next gradient from the weights in the answer to its last push (the version
//! right after that push's round was applied), and nothing is applied until every slot's first push (computed
//! from the starting weights) is in. So every push's base version is implied by the order, and every in-step push
//! is 0 versions stale: the same seed, scenario, slot count and binary give the same sequence of updates, run
//! after run, however the machine schedules the processes. A push whose base is not the one the order implies (an actor that restarted, or was refused for a
//! reason of its own and fetched newer weights) is answered "not applied" once its round is applied, with the
//! weights of that round, so its next push is in step again; the run goes on but is no longer reproducible, which the log says.
//!
//! [`SlotTable`] gives actor ids their slots at registration; [`TurnOrder`] holds pushes until their turn.

use std::collections::{HashMap, VecDeque};
use std::sync::Mutex;

use vsn_proto::v1::ReproducibleSlot;

/// Pushes one slot may have waiting for their turn; a well-behaved actor has one.
pub const MAX_WAITING_PER_SLOT: usize = 4;

/// The seed of actor `index` of a run seeded with `seed`: what `learner train` gives its actors, and what a
/// reproducible run gives its slots.
pub fn actor_seed(seed: u64, index: u32) -> u64 {
    seed.wrapping_mul(1_000_003).wrapping_add(u64::from(index) + 1)
}

/// Actor ids and their slots, given in order of first registration; an id that registers again keeps its slot.
#[derive(Debug)]
pub struct SlotTable {
    slots: u32,
    seed: u64,
    owners: Mutex<HashMap<String, u32>>,
}

/// Why an actor got no slot.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "this reproducible run has {slots} actor slots and all are taken by other actor ids; start no more actors than --actors"
)]
pub struct SlotsTaken {
    /// Slots in the run.
    pub slots: u32,
}

impl SlotTable {
    /// `slots` slots, whose seeds derive from the run's `seed`.
    pub fn new(slots: u32, seed: u64) -> Self {
        Self { slots, seed, owners: Mutex::new(HashMap::new()) }
    }

    /// `actor_id`'s slot: the one it had, else the next free one.
    pub fn assign(&self, actor_id: &str) -> Result<ReproducibleSlot, SlotsTaken> {
        let mut owners = self.owners.lock().expect("slot table lock");
        let slot = match owners.get(actor_id) {
            Some(&slot) => slot,
            None if (owners.len() as u32) < self.slots => {
                let slot = owners.len() as u32;
                owners.insert(actor_id.to_owned(), slot);
                slot
            }
            None => return Err(SlotsTaken { slots: self.slots }),
        };
        Ok(ReproducibleSlot { slot, slots: self.slots, seed: actor_seed(self.seed, slot) })
    }

    /// The slot `actor_id` registered for, if it did.
    pub fn slot_of(&self, actor_id: &str) -> Option<u32> {
        self.owners.lock().expect("slot table lock").get(actor_id).copied()
    }
}

/// One push whose turn came, with the base version the order implies for it.
#[derive(Debug)]
pub struct Turn<T> {
    /// The push (and whatever travels with it).
    pub item: T,
    /// Its slot.
    pub slot: u32,
    /// The base version it must have been computed from to be in step.
    pub expected_base: u64,
}

/// Pushes waiting for their turn, and whose turn it is.
#[derive(Debug)]
pub struct TurnOrder<T> {
    waiting: Vec<VecDeque<T>>,
    /// The version every push of this round must be computed from: the one the last round's update made.
    expected_base: u64,
    /// Turns taken; slot `turn % slots` is next.
    turn: u64,
    /// Whether every slot's first push has come (nothing is applied before).
    started: bool,
}

/// A slot that already has [`MAX_WAITING_PER_SLOT`] pushes waiting.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("actor slot {slot} already has {MAX_WAITING_PER_SLOT} pushes waiting for their turn")]
pub struct SlotFull {
    /// The slot.
    pub slot: u32,
}

impl<T> TurnOrder<T> {
    /// An order of `slots` slots over weights starting at `version`.
    pub fn new(slots: u32, version: u64) -> Self {
        let slots = slots.max(1) as usize;
        Self { waiting: (0..slots).map(|_| VecDeque::new()).collect(), expected_base: version, turn: 0, started: false }
    }

    /// Queues `item` for `slot`'s next turn; gives it back when the slot is out of range or full.
    pub fn wait(&mut self, slot: u32, item: T) -> Result<(), (T, SlotFull)> {
        match self.waiting.get_mut(slot as usize) {
            Some(queue) if queue.len() < MAX_WAITING_PER_SLOT => {
                queue.push_back(item);
                Ok(())
            }
            _ => Err((item, SlotFull { slot })),
        }
    }

    /// The push whose turn it is, when it has come (and every slot's first push has).
    pub fn take_turn(&mut self) -> Option<Turn<T>> {
        if !self.started {
            self.started = self.waiting.iter().all(|queue| !queue.is_empty());
            if !self.started {
                return None;
            }
        }
        let slot = (self.turn % self.waiting.len() as u64) as usize;
        let item = self.waiting[slot].pop_front()?;
        Some(Turn { item, slot: slot as u32, expected_base: self.expected_base })
    }

    /// Ends the turn taken last; true when that ends a round (every slot has had its turn), whose update is then
    /// due.
    pub fn done(&mut self) -> bool {
        self.turn += 1;
        self.turn.is_multiple_of(self.waiting.len() as u64)
    }

    /// The round's update left the weights at `version`: every slot's next push must be computed from them.
    pub fn round_applied(&mut self, version: u64) {
        self.expected_base = version;
    }

    /// Turns taken.
    pub fn turns(&self) -> u64 {
        self.turn
    }

    /// The slots the current round waits for: before the first round, every slot without a push; then those
    /// from the turn due to the round's end that have none waiting.
    pub fn waiting_for(&self) -> Vec<u32> {
        let slots = self.waiting.len() as u64;
        let pending: Vec<u64> = if self.started { (self.turn % slots..slots).collect() } else { (0..slots).collect() };
        pending.into_iter().filter(|&slot| self.waiting[slot as usize].is_empty()).map(|slot| slot as u32).collect()
    }
}

#[cfg(test)]
mod tests {
    use proptest::prelude::*;

    use super::*;

    /// Runs `arrivals` (slot, base version) through an order of `slots` slots the way the apply thread does
    /// (a round with any in-step push is one update); returns the applied (slot, base) in order.
    fn applied(slots: u32, arrivals: &[(u32, u64)]) -> Vec<(u32, u64)> {
        let mut order = TurnOrder::new(slots, 0);
        let (mut version, mut in_round) = (0, false);
        let mut out = Vec::new();
        for &(slot, base) in arrivals {
            order.wait(slot, base).unwrap();
            while let Some(turn) = order.take_turn() {
                if turn.item == turn.expected_base {
                    in_round = true;
                    out.push((turn.slot, turn.item));
                }
                if order.done() {
                    version += u64::from(std::mem::take(&mut in_round));
                    order.round_applied(version);
                }
            }
        }
        out
    }

    #[test]
    fn nothing_is_applied_before_every_slot_has_pushed_then_slots_take_turns() {
        let mut order = TurnOrder::new(3, 7);
        order.wait(1, "b1").unwrap();
        order.wait(0, "a1").unwrap();
        assert!(order.take_turn().is_none(), "slot 2 has not pushed");
        order.wait(2, "c1").unwrap();
        let first = order.take_turn().unwrap();
        assert_eq!((first.item, first.slot, first.expected_base), ("a1", 0, 7));
        assert!(!order.done(), "the round goes on");
        let second = order.take_turn().unwrap();
        assert_eq!((second.item, second.expected_base), ("b1", 7), "every push of a round comes from one version");
        assert!(!order.done());
        order.wait(0, "a2").unwrap();
        assert_eq!(order.take_turn().map(|t| t.item), Some("c1"));
        assert!(order.done(), "slot 2 ends the round");
        order.round_applied(8);
        let next = order.take_turn().unwrap();
        assert_eq!((next.item, next.expected_base), ("a2", 8), "a2 comes from the weights after the first round");
        assert!(!order.done());
        assert!(order.take_turn().is_none(), "slot 1's second push has not come");
        assert_eq!(order.turns(), 4);
    }

    #[test]
    fn the_round_says_which_slots_it_waits_for() {
        let mut order = TurnOrder::new(3, 0);
        assert_eq!(order.waiting_for(), [0, 1, 2]);
        order.wait(1, ()).unwrap();
        assert_eq!(order.waiting_for(), [0, 2], "nothing applied before every slot's first push");
        order.wait(0, ()).unwrap();
        order.wait(2, ()).unwrap();
        while order.take_turn().is_some() {
            order.done();
        }
        // A round done; slot 2 pushes again first: the next round waits for 0 and 1.
        order.wait(2, ()).unwrap();
        assert_eq!(order.waiting_for(), [0, 1]);
        order.wait(0, ()).unwrap();
        assert!(order.take_turn().is_some());
        order.done();
        assert_eq!(order.waiting_for(), [1], "slot 0 had its turn, 2 waits with its push");
    }

    #[test]
    fn a_full_slot_or_one_out_of_range_gives_the_push_back() {
        let mut order = TurnOrder::new(2, 0);
        for n in 0..MAX_WAITING_PER_SLOT {
            order.wait(0, n).unwrap();
        }
        assert_eq!(order.wait(0, 99).unwrap_err(), (99, SlotFull { slot: 0 }));
        assert_eq!(order.wait(2, 98).unwrap_err(), (98, SlotFull { slot: 2 }));
    }

    #[test]
    fn slots_go_to_ids_in_order_of_registration_and_stay_theirs() {
        let table = SlotTable::new(2, 5);
        let a = table.assign("a").unwrap();
        let b = table.assign("b").unwrap();
        assert_eq!((a.slot, b.slot, a.slots), (0, 1, 2));
        assert_eq!(table.assign("a").unwrap(), a, "an id registering again keeps its slot and seed");
        assert_eq!(table.assign("c").unwrap_err(), SlotsTaken { slots: 2 });
        assert_eq!((table.slot_of("b"), table.slot_of("c")), (Some(1), None));
        assert_eq!(a.seed, actor_seed(5, 0));
        assert_ne!(a.seed, b.seed);
    }

    proptest! {
        /// In-step actors (each pushing from the version its last answer gave) are applied in the same order,
        /// with the same bases, whatever order their pushes arrive in.
        #[test]
        fn the_applied_sequence_does_not_depend_on_arrival_order(slots in 1u32..5, rounds in 1usize..=MAX_WAITING_PER_SLOT, seed: u64) {
            // Reference: in-step pushes in turn order. Round r's pushes are based on the version after round r − 1:
            // r.
            let base = |_slot: u32, round: usize| round as u64;
            let mut arrivals: Vec<(u32, u64)> = (0..rounds).flat_map(|r| (0..slots).map(move |s| (s, r))).map(|(s, r)| (s, base(s, r))).collect();
            let expected = applied(slots, &arrivals);
            prop_assert_eq!(expected.len(), rounds * slots as usize, "every in-step push is applied");
            // Shuffle, keeping each slot's own pushes in order (an actor sends its next only after an answer).
            let mut rng = seed;
            let mut shuffled = Vec::new();
            let mut per_slot: Vec<VecDeque<(u32, u64)>> = (0..slots).map(|s| arrivals.iter().copied().filter(|a| a.0 == s).collect()).collect();
            while per_slot.iter().any(|q| !q.is_empty()) {
                rng = rng.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                let live: Vec<usize> = (0..per_slot.len()).filter(|&s| !per_slot[s].is_empty()).collect();
                let pick = live[(rng >> 33) as usize % live.len()];
                shuffled.push(per_slot[pick].pop_front().unwrap());
            }
            arrivals = shuffled;
            prop_assert_eq!(applied(slots, &arrivals), expected);
        }
    }
}
