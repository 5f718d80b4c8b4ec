"""The MuJoCo world of a twin: scene building, the DigitalTwin, rendering."""
