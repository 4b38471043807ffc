//! exod, the exo daemon, as a library: configuration, the offline experiments and their
//! report. The binary (`src/main.rs`) is the command line around it.

pub mod auth;
pub mod config;
pub mod control_loop;
pub mod design;
pub mod desk;
pub mod gains_file;
pub mod identify;
pub mod replay;
pub mod report;
pub mod rt;
pub mod run;
pub mod safety;
pub mod simulate;
pub mod supervision;
pub mod tune;
