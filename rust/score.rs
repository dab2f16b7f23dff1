//! placeholder: filled in by the planner-core work
