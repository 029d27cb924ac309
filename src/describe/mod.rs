//! describe (placeholder until its issue lands).
