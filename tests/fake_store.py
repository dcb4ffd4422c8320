"""The tests' fake store lives in the package (occnet.fake_store), so benches use it too."""
from occnet.fake_store import FOV_DEG, make_fake_store  # noqa: F401
