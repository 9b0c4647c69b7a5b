//! Capture sessions and the capture folder. (Being written.)
