//! Python bindings of the VisionNet engine; see the bindings issue.
