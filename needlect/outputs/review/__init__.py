"""The Rerun recording of a study: what a person opens to review its result."""
