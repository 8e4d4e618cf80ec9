pub mod bench;
pub mod fixtures;
pub mod ingest;
pub mod inspect;
pub mod perf;
pub mod recover;
pub mod validate;
pub mod sim;
