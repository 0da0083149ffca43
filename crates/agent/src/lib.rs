//! The agent side: the exploration environment over the simulator, the map and
//! the planner; the macro-actions (navigate to a frontier, look around); the
//! option-critic policy and the baselines; PPO training and evaluation.
//!
//! Status: not yet implemented; see `docs/ARCHITECTURE.md`.
