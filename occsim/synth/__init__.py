"""Synthetic WOMD scenarios: road layouts, traffic on them, and Scenario-proto TFRecords.

``synthesize`` writes the files that ``occsim synth`` makes; ``make_scenario`` gives one scenario
as a proto. ``layouts`` builds the road networks, ``traffic`` moves the agents on them and
``writer`` turns both into protos.
"""

from occsim.synth.writer import SynthSummary, make_scenario, scenario_id, synthesize

__all__ = ["SynthSummary", "make_scenario", "scenario_id", "synthesize"]
