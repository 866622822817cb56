//! The hdca-farm binary end to end, in one test binary: real supervisor and worker processes,
//! real iceoryx2 messages, real MuJoCo. `common` holds what every group needs (the binary, the
//! Python interpreter, self-removing temporary run directories, metrics readers, readiness waits).

#[macro_use]
mod common;

mod cli;
mod export;
mod farm;
mod faults;
mod hostile;
mod paper;
mod python_workers;
mod records;
#[cfg(feature = "remote")]
mod remote;
mod results;
#[cfg(feature = "remote")]
mod slurm;
mod tasks;
