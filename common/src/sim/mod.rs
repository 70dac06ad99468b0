//! The abstract scene simulator of the paper's section 4.1.
//!
//! The scene is the square [-1, 1] × [-1, 1]. Objects (vehicles) and sensor views are axis-aligned boxes. Each
//! agent step every sensor applies one [`Action`], then the scene runs `ticks_per_step` simulation ticks. A tick:
//! 1. objects whose entry tick has come appear (at the start for initial objects, at a border otherwise, or in
//!    their entry zone when the scenario has zones);
//! 2. every present object moves: it may stop or start, its turn rate drifts, it may reverse (and, with the
//!    traffic options, its heading and speed change by their noise);
//! 3. objects whose centre has left the scene (the traffic options' exit region) are gone for good, as are those
//!    that leave inside it at the options' exit rate;
//! 4. every uncaptured object whose box lies inside a sensor view (by the required fraction) is captured, and
//!    each such first capture earns the team +1.
//!
//! An episode is a pure function of (config, seed). The random draws of the object dynamics never depend on what
//! the sensors do, so every policy run on the same seed faces the same traffic.

mod episode;
mod geometry;
mod layout;
mod objects;

pub use episode::*;
pub use geometry::*;
pub use layout::*;
pub use objects::*;

#[cfg(test)]
mod tests;
