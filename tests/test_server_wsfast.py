"""Whole-buffer WebSocket unmasking gives eventlet's bytes."""
import os
import random

import pytest

from drive_server import wsfast


@pytest.mark.parametrize("length", [0, 1, 2, 3, 4, 5, 7, 8, 125, 126, 4096, 20_001, 65_539])
def test_fast_unmask_equals_eventlet(length):
    rng = random.Random(length)
    data = os.urandom(length)
    for _ in range(3):
        mask = tuple(rng.randrange(256) for _ in range(4))
        offset = rng.randrange(8)
        expected = wsfast.original_apply_mask(data, mask, offset=offset)
        assert wsfast.fast_apply_mask(data, mask, offset=offset) == expected
        assert wsfast.fast_apply_mask(bytearray(data), mask, length=length // 2, offset=offset) == \
            wsfast.original_apply_mask(data, mask, length=length // 2, offset=offset)


def test_install_replaces_and_uninstall_restores():
    from eventlet import websocket as ews

    was = wsfast.is_installed()
    wsfast.install()
    assert ews.RFC6455WebSocket._apply_mask is wsfast.fast_apply_mask
    wsfast.uninstall()
    assert ews.RFC6455WebSocket._apply_mask is wsfast.original_apply_mask
    if was:
        wsfast.install()
