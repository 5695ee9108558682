"""Synthetic glove sessions that read like real ones (see :func:`synth_session`)."""

from vtdata.synth.session import DAMAGES, SessionTruth, SynthConfig, synth_session

__all__ = ["DAMAGES", "SessionTruth", "SynthConfig", "synth_session"]
