//! auvtwin-identifier
