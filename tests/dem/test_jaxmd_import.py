"""granjax loads jax-md's partition and space without the rest of jax-md (`dem.jaxmd_modules`)."""

import subprocess
import sys

SCRIPT = r"""
import sys
from granjax.dem import jaxmd_modules
partition = jaxmd_modules.module("partition")
space = jaxmd_modules.module("space")
loaded = sorted(k for k in sys.modules if k == "jax_md" or k.startswith("jax_md."))
assert loaded == ["jax_md.dataclasses", "jax_md.partition", "jax_md.space", "jax_md.util"], loaded
assert jaxmd_modules.module("partition") is partition  # loaded once
import jax_md  # the user's own import afterwards: the real package, the same submodules
assert jax_md.partition is partition and jax_md.space is space
assert "jax_md.rigid_body" in sys.modules and hasattr(jax_md, "energy")
print("ok")
"""


def test_partition_and_space_load_alone_and_a_later_full_import_shares_them():
    # A fresh interpreter: this process may have imported jax-md already.
    out = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"
