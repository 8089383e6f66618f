//! mdqn from Python (`import mdqn`): the adapter between mdqn's crates and
//! PyO3. Everything it exposes is computed by those crates; this crate only
//! converts arguments, results and errors. The Python side of the package
//! (`python/mdqn/`) wraps it into `gymnasium.Env`, numpy and pandas.

#[cfg(feature = "python")]
mod binding;
