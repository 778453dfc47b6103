"""``python -m viewer.imagery``: write the generated patterns as PNGs into viewer/imagery/."""

from viewer.imagery import write_all

for path in write_all():
    print(path)
