//! Timestamp matching between the RGB-D stream and the DSLR stills. (Being written.)
