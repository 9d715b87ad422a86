//! Renderers of results for people and programs: SVG maps (tables and JSON live with the
//! commands that print them). Renderers take any `W: Write` and never compute results.
pub mod svg;
