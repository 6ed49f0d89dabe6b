"""The doc-block collector: fences, info strings and doc-test annotations (tests/docs/blocks.py)."""

from __future__ import annotations

from tests.docs.blocks import indented_commands, page_blocks

PAGE = '''# A page

<!-- doc-test: check (downloads the weights) -->
```bash
curl -LO https://example.org/w.zip
```

<!-- doc-test: replace "--size bench" "--size tiny" -->
<!-- doc-test: slow -->
```sh
dsdtool demo --size bench --out o
```

<!-- doc-test: exit 2 -->
```console
$ dsdtool extract --dataset nope
error: unknown dataset 'nope'
```

<!-- doc-test: replace "absent" "x" -->
<!-- doc-test: sometimes -->
<!-- doc-test: skip (no longer an annotation) -->
```py
x = 1
```

```text
output only
```

````
```python
nested = "a fence inside a longer fence is text"
```
````

    dsdtool report tables --scores s.csv
'''


def test_fences_info_strings_and_annotations(tmp_path):
    page = tmp_path / "page.md"
    page.write_text(PAGE)
    checked, demo, failure, bad, text, nested = page_blocks(page)
    assert (checked.id, checked.kind, checked.check) == ("page.md:4", "shell", "downloads the weights")
    assert demo.slow and demo.replace == [("--size bench", "--size tiny")]
    assert demo.source() == "dsdtool demo --size tiny --out o\n" and not demo.problems
    assert failure.exit_code == 2 and failure.source() == "dsdtool extract --dataset nope"
    assert bad.kind == "python" and len(bad.problems) == 3  # OLD not in the block; an unknown annotation; skip
    assert text.kind is None and nested.kind is None and "nested" in nested.code
    assert indented_commands(page) == ["page.md:37"]
