pub mod act;
pub mod bench;
pub mod data;
pub mod eval;
pub mod info;
pub mod plot;
pub mod serve;
pub mod train;
