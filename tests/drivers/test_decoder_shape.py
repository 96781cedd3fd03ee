"""Every shipped device model decodes through one method: ``feed(chunk, received_ns)``."""

from __future__ import annotations

import pytest

from mocapd.drivers import registry
from mocapd.drivers.decoder import Decoder

MODELS = registry.registered_models()


@pytest.mark.parametrize("model", MODELS)
def test_each_offline_decoder_has_the_one_shape(model):
    decoder = registry.get_driver(model).decoder_for("d", {})
    assert isinstance(decoder, Decoder)
    assert decoder.feed.__name__ == "feed"
    assert not hasattr(decoder, "feed_report") and not hasattr(decoder, "feed_message")


def test_the_shipped_models_are_all_checked():
    assert {"flock", "fastrak", "liberty", "hydra", "xsens-can"} <= set(MODELS)
