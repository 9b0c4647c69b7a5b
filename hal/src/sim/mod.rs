//! The simulated rig. (Being written.)
