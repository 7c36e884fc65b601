"""The operator's program: command line, session flow, inputs, operator window, Rerun streaming."""
