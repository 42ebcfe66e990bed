"""agentd: a peer-to-peer runtime for multi-agent control, one process per agent over Zenoh,
recorded in Rerun. First controller: Psillakis' PI consensus error transformation with
Nussbaum gains (see README)."""

__version__ = "0.1.0"
