"""Recorder: every tagvio key (or a filter) into MCAP; replay feeds a recording back."""
