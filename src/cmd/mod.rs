pub mod fixtures;
pub mod ingest;
pub mod inspect;
pub mod perf;
pub mod recover;
pub mod validate;
