"""File and wire formats: the topology TOML parser and validation, the stage/telemetry wire
codec, the Rerun recording layout and the .rrd reader. Imports the core, never the runtime."""
