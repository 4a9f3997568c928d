//! The criterion benchmarks of the pure cores live in `benches/`
//! (`cargo bench -p auvtwin-criterion`): the paper's EDMD fit and a large
//! streamed one, and the MPC step at each horizon. The figures of the
//! services (`auvtwin bench …`) are in `auvtwin-bench`.
