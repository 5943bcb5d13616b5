import pytest
import torch

# One intra-op thread: the test models are tiny, and on a loaded 2-core machine two threads
# per process slow them down many times over.
torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _no_handler_on_a_closed_stream():
    """A logging handler made during a test (``efficientfuser train``'s, Lightning's at its
    first import) writes to that test's captured stderr, which closes with the test: point
    such handlers at the process's own stderr afterwards."""
    import logging
    import sys

    yield
    loggers = [logging.getLogger()] + [
        v for v in logging.root.manager.loggerDict.values() if isinstance(v, logging.Logger)
    ]
    for logger in loggers:
        for handler in logger.handlers:
            if type(handler) is logging.StreamHandler and handler.stream is not sys.__stderr__:
                handler.stream = sys.__stderr__  # not setStream: it flushes the closed one
