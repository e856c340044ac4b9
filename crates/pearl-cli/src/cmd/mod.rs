pub mod act;
pub mod info;
