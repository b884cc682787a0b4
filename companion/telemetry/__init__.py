"""MQTT telemetry to the ground: topics, versioned JSON payloads, a non-blocking publisher.

See docs/telemetry.md for the wire contract.
"""

from companion.telemetry.config import BrokerUrl, MqttConfig, parse_mqtt_url
from companion.telemetry.publisher import TelemetryPublisher, TelemetryStats

__all__ = ["BrokerUrl", "MqttConfig", "TelemetryPublisher", "TelemetryStats", "parse_mqtt_url"]
