//! bex on-robot core (being written: see issue 3).
#![no_std]
#![forbid(unsafe_code)]
