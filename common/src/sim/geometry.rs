//! The scene's geometry: its square, the sensors' actions and views, boxes and the capture rule.

/// Half the side of the scene: coordinates run from `-SCENE_HALF` to `SCENE_HALF`.
pub const SCENE_HALF: f64 = 1.0;
/// The side of the scene in scene units; config fractions are multiplied by it.
pub const SCENE_SIDE: f64 = 2.0 * SCENE_HALF;

/// One sensor decision. The discriminants are the policy's output indices.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Action {
    /// Do nothing.
    Stay = 0,
    /// Move towards +y.
    Up = 1,
    /// Move towards -y.
    Down = 2,
    /// Move towards -x.
    Left = 3,
    /// Move towards +x.
    Right = 4,
}

impl Action {
    /// Every action, in index order.
    pub const ALL: [Action; 5] = [Action::Stay, Action::Up, Action::Down, Action::Left, Action::Right];
    /// The four moves, without `Stay`.
    pub const MOVES: [Action; 4] = [Action::Up, Action::Down, Action::Left, Action::Right];
    /// Number of actions, the width of the policy head.
    pub const COUNT: usize = 5;

    /// The action with this output index, if any.
    pub fn from_index(index: usize) -> Option<Self> {
        Self::ALL.get(index).copied()
    }

    /// The output index of this action.
    pub fn index(self) -> usize {
        self as usize
    }

    /// The unit direction of this action.
    pub fn direction(self) -> (f64, f64) {
        match self {
            Action::Stay => (0.0, 0.0),
            Action::Up => (0.0, 1.0),
            Action::Down => (0.0, -1.0),
            Action::Left => (-1.0, 0.0),
            Action::Right => (1.0, 0.0),
        }
    }
}

/// An axis-aligned box given by its min and max corners.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Aabb {
    /// Left edge.
    pub x0: f64,
    /// Bottom edge.
    pub y0: f64,
    /// Right edge.
    pub x1: f64,
    /// Top edge.
    pub y1: f64,
}

impl Aabb {
    /// The box with this centre and size.
    pub fn centred(cx: f64, cy: f64, width: f64, height: f64) -> Self {
        Self { x0: cx - width / 2.0, y0: cy - height / 2.0, x1: cx + width / 2.0, y1: cy + height / 2.0 }
    }

    /// The whole scene.
    pub fn scene() -> Self {
        Self { x0: -SCENE_HALF, y0: -SCENE_HALF, x1: SCENE_HALF, y1: SCENE_HALF }
    }

    /// Width in scene units.
    pub fn width(&self) -> f64 {
        self.x1 - self.x0
    }

    /// Height in scene units.
    pub fn height(&self) -> f64 {
        self.y1 - self.y0
    }

    /// Area in square scene units.
    pub fn area(&self) -> f64 {
        self.width() * self.height()
    }

    /// The centre point.
    pub fn centre(&self) -> (f64, f64) {
        ((self.x0 + self.x1) / 2.0, (self.y0 + self.y1) / 2.0)
    }

    /// Whether `inner` lies wholly inside this box (edges included).
    pub fn contains(&self, inner: &Aabb) -> bool {
        inner.x0 >= self.x0 && inner.x1 <= self.x1 && inner.y0 >= self.y0 && inner.y1 <= self.y1
    }

    /// Area of the overlap with `other`, 0 when they are apart.
    pub fn intersection_area(&self, other: &Aabb) -> f64 {
        let w = self.x1.min(other.x1) - self.x0.max(other.x0);
        let h = self.y1.min(other.y1) - self.y0.max(other.y0);
        if w > 0.0 && h > 0.0 { w * h } else { 0.0 }
    }

    /// This box moved by (dx, dy).
    pub fn translated(&self, dx: f64, dy: f64) -> Self {
        Self { x0: self.x0 + dx, y0: self.y0 + dy, x1: self.x1 + dx, y1: self.y1 + dy }
    }

    /// `[x0, y0, x1, y1]`, as traces write boxes.
    pub fn corners(&self) -> [f64; 4] {
        [self.x0, self.y0, self.x1, self.y1]
    }
}

/// Whether `view` captures `object_box`: the share of the box's area inside the view reaches `required_fraction`.
/// A fraction of 1 means plain containment, which needs no area arithmetic and so has no rounding at the edges.
pub fn captures(view: &Aabb, object_box: &Aabb, required_fraction: f64) -> bool {
    if required_fraction >= 1.0 {
        view.contains(object_box)
    } else {
        view.intersection_area(object_box) >= required_fraction * object_box.area()
    }
}

/// A narrow-view camera.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sensor {
    /// The area this camera sees at high resolution.
    pub view: Aabb,
    /// Distance moved per agent step, in scene units.
    pub speed: f64,
}

impl Sensor {
    /// Moves the view by one action, then clamps it so that it stays inside the scene.
    pub fn apply(&mut self, action: Action) {
        let (ux, uy) = action.direction();
        let moved = self.view.translated(ux * self.speed, uy * self.speed);
        let dx = clamp_shift(moved.x0, moved.x1);
        let dy = clamp_shift(moved.y0, moved.y1);
        self.view = moved.translated(dx, dy);
    }
}

/// The shift that brings the interval [lo, hi] back inside the scene (intervals never exceed the scene's side).
pub(super) fn clamp_shift(lo: f64, hi: f64) -> f64 {
    if lo < -SCENE_HALF {
        -SCENE_HALF - lo
    } else if hi > SCENE_HALF {
        SCENE_HALF - hi
    } else {
        0.0
    }
}
