"""Train tests run torch single-threaded: their tensors are tiny, one thread is fastest, and it is
fair on a shared 2-core machine."""

import pytest
import torch


@pytest.fixture(autouse=True)
def _one_torch_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
