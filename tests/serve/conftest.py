import threading
import time

import pytest
import torch


@pytest.fixture(scope="session")
def tiny_export(tmp_path_factory):
    """(data root, run dir, export dir) of a tiny trained FINE discrete run, the no-detector
    variant (l_t is the no-box token, so a step needs only the image)."""
    from finevln.serve.export import export_policy
    from serve_helpers import make_tiny_run

    torch.set_num_threads(1)
    tmp = tmp_path_factory.mktemp("serve")
    root, run = make_tiny_run(tmp, extra=("fine.location_cue=none",))
    return root, run, export_policy(run, tmp / "export")


@pytest.fixture(scope="session")
def detector_export(tiny_export, tmp_path_factory):
    """The export of a tiny FINE run with the paper's default: l_t from a detector at every
    observation (its data root is tiny_export's)."""
    from finevln.serve.export import export_policy
    from serve_helpers import make_tiny_run

    tmp = tmp_path_factory.mktemp("serve_detector")
    _root, run = make_tiny_run(tmp)
    return export_policy(run, tmp / "export")


class RunningServer:
    """A real uvicorn server on 127.0.0.1 and a free port, in a thread of this process."""

    def __init__(self, service, **kwargs):
        from finevln.serve.server import make_server
        from serve_helpers import free_port

        self.service = service
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.server = make_server(service, host="127.0.0.1", port=self.port, **kwargs)
        self.thread = threading.Thread(target=self.server.run, daemon=True)
        self.thread.start()
        deadline = time.monotonic() + 20
        while not self.server.started:
            if time.monotonic() > deadline or not self.thread.is_alive():
                raise RuntimeError("server did not start")
            time.sleep(0.02)

    def stop(self):
        self.server.should_exit = True
        self.thread.join(10)


@pytest.fixture
def start_server(tiny_export):
    from finevln.serve.service import PolicyService

    started = []

    def start(token=None, max_body_bytes=None, export=None, **service_kwargs):
        service = PolicyService(export or tiny_export[2], **service_kwargs)
        kw = {"token": token}
        if max_body_bytes:
            kw["max_body_bytes"] = max_body_bytes
        s = RunningServer(service, **kw)
        started.append(s)
        return s

    yield start
    for s in started:
        s.stop()
