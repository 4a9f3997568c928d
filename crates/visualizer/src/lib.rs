//! auvtwin-visualizer
