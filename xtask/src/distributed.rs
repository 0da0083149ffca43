//! `train --distributed`: one rank of a data-parallel run over MPI
//! (Open MPI or any MPI the `mpi` crate builds against), in the runner's
//! `mpi` feature. The training side is [`agent::oc::collective`]; this
//! module gives it MPI's exchanges.
//!
//! Sums are a reduce to rank 0 followed by a broadcast of its result, so
//! that every rank applies the same bits whatever order the MPI library
//! adds in (an all-reduce may round differently on different ranks).

use agent::oc::Collective;
use anyhow::Result;

/// The MPI environment of a process, from its start to its end.
pub struct Session {
    #[cfg(feature = "mpi")]
    universe: mpi::environment::Universe,
}

impl Session {
    /// Starts MPI.
    ///
    /// # Errors
    /// A runner built without the `mpi` feature, or MPI failed to start.
    pub fn start() -> Result<Session> {
        #[cfg(feature = "mpi")]
        {
            let (universe, _) = mpi::initialize_with_threading(mpi::Threading::Funneled)
                .ok_or_else(|| anyhow::anyhow!("MPI was started already in this process"))?;
            Ok(Session { universe })
        }
        #[cfg(not(feature = "mpi"))]
        {
            anyhow::bail!(
                "--distributed needs a runner built with MPI: \
                 `cargo build --release -p xtask --features mpi`, then \
                 `mpirun -np K target/release/xtask train --distributed ...` \
                 (docs/cluster.md)"
            )
        }
    }

    /// This process's rank and the number of ranks.
    pub fn rank_size(&self) -> (usize, usize) {
        #[cfg(feature = "mpi")]
        {
            use mpi::traits::Communicator;
            let w = self.universe.world();
            (w.rank() as usize, w.size() as usize)
        }
        #[cfg(not(feature = "mpi"))]
        (0, 1)
    }

    /// The exchanges between the ranks, for the trainer.
    pub fn collective(&self) -> Box<dyn Collective> {
        #[cfg(feature = "mpi")]
        {
            Box::new(imp::World(self.universe.world()))
        }
        #[cfg(not(feature = "mpi"))]
        Box::new(agent::oc::Single)
    }

    /// Ends every rank of the run with `code` (a rank that failed alone
    /// would leave the others waiting in an exchange).
    pub fn abort(&self, code: i32) -> ! {
        #[cfg(feature = "mpi")]
        {
            use mpi::traits::Communicator;
            self.universe.world().abort(code)
        }
        #[cfg(not(feature = "mpi"))]
        std::process::exit(code)
    }
}

#[cfg(feature = "mpi")]
mod imp {
    use agent::oc::Collective;
    use mpi::collective::SystemOperation;
    use mpi::datatype::PartitionMut;
    use mpi::topology::SimpleCommunicator;
    use mpi::traits::*;
    use mpi::Count;

    /// `MPI_COMM_WORLD`.
    pub(super) struct World(pub(super) SimpleCommunicator);

    impl Collective for World {
        fn rank(&self) -> usize {
            self.0.rank() as usize
        }

        fn size(&self) -> usize {
            self.0.size() as usize
        }

        fn sum(&self, data: &mut [f32]) {
            let root = self.0.process_at_rank(0);
            if self.0.rank() == 0 {
                let mut out = vec![0.0f32; data.len()];
                root.reduce_into_root(&data[..], &mut out[..], SystemOperation::sum());
                data.copy_from_slice(&out);
            } else {
                root.reduce_into(&data[..], SystemOperation::sum());
            }
            root.broadcast_into(data);
        }

        fn broadcast(&self, data: &mut [f32]) {
            self.0.process_at_rank(0).broadcast_into(data);
        }

        fn all_gather(&self, bytes: &[u8]) -> Vec<Vec<u8>> {
            let n = self.0.size() as usize;
            let mine = bytes.len() as Count;
            let mut counts: Vec<Count> = vec![0; n];
            self.0.all_gather_into(&mine, &mut counts[..]);
            let displs: Vec<Count> = counts
                .iter()
                .scan(0, |acc, &c| {
                    let d = *acc;
                    *acc += c;
                    Some(d)
                })
                .collect();
            let total: usize = counts.iter().map(|&c| c as usize).sum();
            let mut buf = vec![0u8; total];
            {
                let mut part = PartitionMut::new(&mut buf[..], &counts[..], &displs[..]);
                self.0.all_gather_varcount_into(bytes, &mut part);
            }
            counts
                .iter()
                .zip(&displs)
                .map(|(&c, &d)| buf[d as usize..(d + c) as usize].to_vec())
                .collect()
        }
    }
}
