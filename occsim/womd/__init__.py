"""Reading WOMD's Scenario-format TFRecords."""
