//! Links to the drone: CRTP bytes and the transports that carry them.

pub mod crtp;
