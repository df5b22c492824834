//! `groundstation-core`: the planning numerics of `groundstation`, from a scene to a
//! navigation field.
//!
//! A value travels scene → mesh → fem → features → model → solve → field; `targets`
//! computes the fast-marching distances the model is trained against, `grid` reads the
//! street maps of the learning datasets and `plan` runs the whole chain with its cache.
//! This crate is compiled at `opt-level = 3` in every profile (the workspace's
//! `Cargo.toml`), so faer's, spade's and rstar's generic code, which is instantiated
//! here, runs optimised even in the dev profile the README's commands use. Nothing in it
//! knows about flight, links, plotting or the command line.

pub mod eigen;
pub mod factor;
pub mod features;
pub mod fem;
pub mod field;
pub mod grid;
pub mod mesh;
pub mod model;
pub mod plan;
pub mod scene;
pub mod solve;
pub mod targets;

/// A closed set of named options (an operator variant, a goal mode, an objective): what a
/// command-line front end needs to offer them, without this crate knowing the front end.
pub trait Choice: Copy + PartialEq + Send + Sync + 'static {
    /// Every option, in the order a help text lists them.
    const ALL: &'static [Self];

    /// The option's lower-case name, as on the command line and in config files.
    fn name(self) -> &'static str;

    /// One line on what the option does.
    fn help(self) -> &'static str;

    /// The option named `name`, if any.
    fn from_name(name: &str) -> Option<Self> {
        Self::ALL.iter().copied().find(|c| c.name() == name)
    }
}
