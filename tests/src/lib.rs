//! auvtwin-tests
