//! SOLE (stationary obstacle-laden environment): the numerical flow map of the paper's Section
//! "Numerical Approach" and Algorithm 5.
//!
//! The arena is split into channels between rows of obstacles ([`channels`]); each channel is
//! meshed as a structured grid, the image of a planning rectangle `S_j` in the `(phi, psi)` plane,
//! by solving the Thompson-Thames-Mastin (Winslow) equations ([`mesh`]); [`SoleMap`] ([`map`])
//! then maps agents between the arena and the planning plane. Agents slide along grid lines
//! `psi = const` by advancing `phi`; [`SolePlanner`] ([`planner`]) does that behind the
//! [`Planner`](crate::Planner) trait.
//!
//! Frames: the *world* frame is the arena's `(x, y)`; the *channel* frame is the world rotated by
//! the team's constant direction `theta` (Algorithm 5 with its typo fixed):
//! `X = x cos theta + y sin theta`, `Y = y cos theta - x sin theta`. The arena rectangle is given in
//! the channel frame, obstacles and agents in the world frame.
//!
//! Safety (notes §2.10): obstacles are inflated by `mu + eta` before meshing (exact Minkowski sum
//! with a disc, see [`obstacles`]), channel boundaries are conservative polylines outside the
//! inflated shapes, every cell's Jacobian is checked, and each agent's grid line is sampled and its
//! clearance to every uninflated obstacle verified.
//!
//! ```
//! use streamline_flow::sole::{Arena, Obstacle, Point, SoleMap, SoleOptions, MeshOptions};
//!
//! let arena = Arena::new(-2.5, 2.5, -2.5, 2.5);
//! let obstacles = [Obstacle::diamond(Point::new(0.0, 0.0), 0.3, 0.3)];
//! let options = SoleOptions {
//!     mesh: MeshOptions { nodes_phi: 41, nodes_psi: 9, ..MeshOptions::default() },
//!     ..SoleOptions::default()
//! };
//! let map = SoleMap::build(&arena, &obstacles, &options)?;
//! assert_eq!(map.channel_count(), 2);
//! let agents = map.place_agents(&[Point::new(-2.4, 1.0)])?;
//! let moved = map.advance(&agents, 0.05, 0.1)?;
//! assert!(moved[0].position.x > -2.4);
//! # Ok::<(), streamline_flow::sole::SoleError>(())
//! ```

// Comparisons are written `!(v > 0.0)` on purpose throughout: a NaN must fail every check.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod channels;
pub mod map;
pub mod mesh;
pub mod obstacles;
pub mod planner;

pub use channels::{Arena, Rows};
pub use map::{AgentMotion, Clearance, Forward, PlanningPoint, SoleMap};
pub use mesh::{Grid, IterationRecord, MeshOptions, MeshReport, Solver};
pub use obstacles::Obstacle;
pub use planner::{ChannelSummary, PlacementClearance, SoleDiagnostics, SolePlanner};

/// A point or vector in the plane, metres (or metres per second for velocities); the frame is
/// stated where it is used.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Point {
    /// First coordinate, metres.
    pub x: f64,
    /// Second coordinate, metres.
    pub y: f64,
}

impl Point {
    /// The point `(x, y)`.
    pub const fn new(x: f64, y: f64) -> Self {
        Point { x, y }
    }

    /// True when both coordinates are finite.
    pub fn is_finite(&self) -> bool {
        self.x.is_finite() && self.y.is_finite()
    }

    pub(crate) fn sub(self, o: Point) -> Point {
        Point::new(self.x - o.x, self.y - o.y)
    }

    pub(crate) fn scale(self, s: f64) -> Point {
        Point::new(self.x * s, self.y * s)
    }

    pub(crate) fn dot(self, o: Point) -> f64 {
        self.x * o.x + self.y * o.y
    }

    pub(crate) fn cross(self, o: Point) -> f64 {
        self.x * o.y - self.y * o.x
    }

    pub(crate) fn norm(self) -> f64 {
        self.x.hypot(self.y)
    }
}

/// The rotation between the world frame and the channel frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Frame {
    cos: f64,
    sin: f64,
}

impl Frame {
    pub(crate) fn new(theta: f64) -> Self {
        Frame {
            cos: theta.cos(),
            sin: theta.sin(),
        }
    }

    /// World `(x, y)` to channel `(X, Y)`: `X = x cos + y sin`, `Y = y cos - x sin`.
    pub(crate) fn to_channel(self, p: Point) -> Point {
        Point::new(
            p.x * self.cos + p.y * self.sin,
            p.y * self.cos - p.x * self.sin,
        )
    }

    /// Channel `(X, Y)` to world `(x, y)` (Algorithm 5 line 15); also rotates vectors.
    pub(crate) fn to_world(self, p: Point) -> Point {
        Point::new(
            p.x * self.cos - p.y * self.sin,
            p.x * self.sin + p.y * self.cos,
        )
    }
}

/// Options of the SOLE map.
#[derive(Clone, Debug, PartialEq)]
pub struct SoleOptions {
    /// Team direction `theta`, radians, world frame (counter-clockwise from world x).
    pub theta_rad: f64,
    /// Agent radius `mu`, metres.
    pub agent_radius_m: f64,
    /// Tracking error bound `eta`, metres. Obstacles are inflated by `mu + eta`.
    pub tracking_error_m: f64,
    /// How obstacles are grouped into rows.
    pub rows: Rows,
    /// Grid size and solver.
    pub mesh: MeshOptions,
    /// A channel narrower than this anywhere (between its boundary polylines) is pinched, metres.
    pub min_channel_height_m: f64,
    /// Samples per grid cell (along `phi`) when verifying the clearance of a grid line.
    pub clearance_samples_per_cell: usize,
}

impl Default for SoleOptions {
    /// `theta = 0`; `mu = 0.05 m` (a Crazyflie 2.1 with propeller guards is about 10 cm across);
    /// `eta = 0.05 m`; automatic rows with a 5 cm tolerance; the default mesh; channels at least
    /// 2 cm high; 8 clearance samples per cell.
    fn default() -> Self {
        SoleOptions {
            theta_rad: 0.0,
            agent_radius_m: 0.05,
            tracking_error_m: 0.05,
            rows: Rows::default(),
            mesh: MeshOptions::default(),
            min_channel_height_m: 0.02,
            clearance_samples_per_cell: 8,
        }
    }
}

/// Everything that can go wrong building or using a SOLE map.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum SoleError {
    /// The arena is empty or not finite.
    #[error("arena must be finite with x_max > x_min and y_max > y_min")]
    InvalidArena,
    /// An obstacle footprint is malformed.
    #[error("obstacle {obstacle}: {reason}")]
    InvalidObstacle {
        /// Index of the obstacle in the input slice.
        obstacle: usize,
        /// What is wrong.
        reason: &'static str,
    },
    /// An option is out of range.
    #[error("invalid option: {0}")]
    InvalidOptions(&'static str),
    /// Row ordinates are not strictly increasing or not strictly inside the arena.
    #[error("row ordinates must be strictly increasing and strictly inside the arena")]
    InvalidRows,
    /// With explicit rows, an obstacle's centroid is too far from every row.
    #[error("obstacle {obstacle} (centroid Y {centroid_y_m} m) is not on any row")]
    ObstacleOffRow {
        /// Index of the obstacle.
        obstacle: usize,
        /// Its centroid ordinate, metres, channel frame.
        centroid_y_m: f64,
    },
    /// A channel closes: the inflated obstacles above and below leave less than the minimum
    /// height.
    #[error("channel {channel} is pinched at X = {x_m} m (height {height_m} m)")]
    PinchedChannel {
        /// Channel index `j` (0 = bottom channel).
        channel: usize,
        /// Abscissa of the first boundary node where it closes, metres, channel frame.
        x_m: f64,
        /// Height left there, metres (negative when the boundaries cross).
        height_m: f64,
    },
    /// The grid solver hit its iteration cap.
    #[error(
        "channel {channel}: mesh not converged after {iterations} iterations (last update {residual} m)"
    )]
    NotConverged {
        /// Channel index.
        channel: usize,
        /// Iterations done (SOR sweeps or multigrid cycles).
        iterations: usize,
        /// Largest node update of the last iteration, metres.
        residual: f64,
    },
    /// A cell of the final grid is folded or degenerate.
    #[error("channel {channel}: cell ({i}, {k}) is folded (Jacobian {jacobian})")]
    FoldedCell {
        /// Channel index.
        channel: usize,
        /// Cell index along `phi` (0-based).
        i: usize,
        /// Cell index along `psi` (0-based).
        k: usize,
        /// Smallest Jacobian found in the cell (`dX/dphi dY/dpsi - dX/dpsi dY/dphi`, dimensionless).
        jacobian: f64,
    },
    /// A planning point lies outside its channel's rectangle or names no channel.
    #[error("planning point outside the map")]
    OutsidePlanningSpace,
    /// An agent starts inside an obstacle footprint.
    #[error("agent {agent} starts inside obstacle {obstacle}")]
    AgentInObstacle {
        /// Index of the agent in the input slice.
        agent: usize,
        /// Index of the obstacle.
        obstacle: usize,
    },
    /// An agent is outside every channel (outside the arena or in an obstacle's safety margin).
    #[error("agent {agent} at ({x_m}, {y_m}) is outside every channel")]
    AgentOutsideChannels {
        /// Index of the agent.
        agent: usize,
        /// Its position, metres, world frame.
        x_m: f64,
        /// Its position, metres, world frame.
        y_m: f64,
    },
    /// An agent's grid line passes too close to an obstacle.
    #[error(
        "agent {agent}: path clears obstacle {obstacle} by {clearance_m} m < {required_m} m (phi = {phi_m} m)"
    )]
    InsufficientClearance {
        /// Index of the agent.
        agent: usize,
        /// Index of the obstacle.
        obstacle: usize,
        /// Guaranteed clearance found, metres.
        clearance_m: f64,
        /// Required clearance `mu + eta`, metres.
        required_m: f64,
        /// Where along the line, metres (planning plane).
        phi_m: f64,
    },
}
