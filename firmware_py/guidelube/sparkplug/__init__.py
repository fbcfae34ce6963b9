"""Sparkplug B (Eclipse Sparkplug 3.0) for the box: an edge node beside the JSON topics
([mqtt] sparkplug = true). metrics.py is the metric table (names, aliases, types, units,
deadbands) and the payload codec; node.py the edge node on its own MQTT connection.
Needs protobuf, the `sparkplug` extra of the edge distribution (`pip install .[sparkplug]`):
nothing here is imported by a controller that does not use it."""
