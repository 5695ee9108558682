"""A store out to the tools robot-learning people already use: LeRobot v3 datasets (:mod:`.lerobot`),
one MCAP per session for Foxglove and for ``vtdata ingest`` (:mod:`.mcap`); ``vtdata export`` is
:mod:`.command`. LeRobot datasets come back in with ``vtdata import-lerobot`` (:mod:`.lerobot_import`)."""
