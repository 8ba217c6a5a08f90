//! Integration tests: each reads like a user session at a terminal.

mod util;

mod build;
mod corpus;
mod crossepoch;
mod embed;
mod errors;
mod eval;
mod export;
mod features;
mod locate;
mod reliability;
mod serve;
mod shards;
mod slurm;
mod stream;
