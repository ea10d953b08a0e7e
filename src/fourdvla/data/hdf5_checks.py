"""Checks that make an HDF5 file from an untrusted source safe to read: everything it holds is
in the file itself, every declared size is backed by bytes stored in the file, and shapes are
checked from the declarations before anything is read.

HDF5 lets a file point elsewhere: soft and external links, datasets with external raw storage
(a byte range of any other file, ``/etc/passwd`` included) and virtual datasets (slices of other
files). It also lets a small file declare a huge dataset whose chunks were never written: reading
it returns fill values, so a 10 KB file can declare 40 M steps and make a reader allocate
gigabytes. These checks refuse both before anything is read.
"""

from __future__ import annotations

import math

# Filters whose output is at most about 1000 times smaller than their input (deflate's bound is
# 1032:1, LZF's far lower; shuffle and fletcher32 keep the size): with every chunk stored, what
# a file declares is at most about 1000 times what it holds.
BOUNDED_FILTERS = {1: "gzip", 2: "shuffle", 3: "fletcher32", 32000: "lzf"}


class RefusedFile(ValueError):
    """An HDF5 file refused before reading: it points outside itself, declares data it does not
    store, or declares other shapes than the reader asks for."""


def check_self_contained(file) -> None:
    """Raise RefusedFile unless the open ``h5py.File`` ``file`` has hard links only and every
    dataset's data in the file: no external or virtual storage, no filter outside
    ``BOUNDED_FILTERS``, every chunk (or the contiguous block) stored, and no more stored bytes
    than the file has. Through h5py's low-level API: the high-level one costs milliseconds."""
    import h5py  # the sim, droid, rlds and train extras

    links, objects = [], []
    file.id.links.visit(lambda name, info: links.append((name, info.type)), info=True)
    for name, kind in links:
        if kind != h5py.h5l.TYPE_HARD:
            what = {h5py.h5l.TYPE_SOFT: "a soft", h5py.h5l.TYPE_EXTERNAL: "an external"}
            link = f"{what.get(kind, 'a user-defined')} link"
            raise RefusedFile(f"{name.decode()}: {link} (links are refused)")
    h5py.h5o.visit(file.id, lambda name, info: objects.append((name, info.type)), info=True)
    stored = 0
    for name, kind in objects:
        if kind != h5py.h5o.TYPE_DATASET:
            continue
        dataset = h5py.h5d.open(file.id, name)
        problem = _storage_problem(dataset)
        if problem:
            raise RefusedFile(f"{name.decode()}: {problem}")
        stored += dataset.get_storage_size()
    size = file.id.get_filesize()
    if stored > size:
        raise RefusedFile(f"its datasets claim {stored} stored bytes, the file has {size}")


def _storage_problem(dataset) -> str | None:
    """What is wrong with where the dataset (an ``h5py.h5d.DatasetID``) keeps its data."""
    import h5py  # the sim, droid, rlds and train extras

    plist = dataset.get_create_plist()
    layout = plist.get_layout()
    if layout == h5py.h5d.VIRTUAL:
        return "a virtual dataset (data in other files is refused)"
    if plist.get_external_count():
        return "external raw storage (data in other files is refused)"
    filters = [plist.get_filter(i)[0] for i in range(plist.get_nfilters())]
    unbounded = [f for f in filters if f not in BOUNDED_FILTERS]
    if unbounded:
        return f"filters {unbounded} are not among {sorted(BOUNDED_FILTERS.values())}"
    shape, kind = dataset.shape, dataset.get_type()
    if shape is None:  # a null dataspace (h5py.Empty): no data to store
        return None
    if layout != h5py.h5d.CHUNKED:  # contiguous or compact: one block of all the data
        # A variable-length element is stored as a reference into the file's heap.
        variable = kind.get_class() == h5py.h5t.VLEN or (
            kind.get_class() == h5py.h5t.STRING and kind.is_variable_str()
        )
        declared = math.prod(shape) * (1 if variable else kind.get_size())
        stored = dataset.get_storage_size()
        if stored < declared:
            return f"declares {shape} ({declared} bytes) but stores {stored} bytes"
        return None
    chunk = plist.get_chunk()
    needed = math.prod(math.ceil(n / c) for n, c in zip(shape, chunk, strict=True))
    chunks = dataset.get_num_chunks()
    if chunks != needed:
        return f"declares {shape} in {needed} chunks but stores {chunks}"
    return None


def text_attribute(obj, key: str) -> str | None:
    """The scalar string attribute ``key`` of a file, group or dataset, or None when it is
    missing or not a scalar string (an array attribute is never read)."""
    if key not in obj.attrs:
        return None
    attribute = obj.attrs.get_id(key)
    if attribute.shape != () or attribute.dtype.kind not in "OSU":
        return None
    value = obj.attrs[key]
    return value.decode(errors="replace") if isinstance(value, bytes) else str(value)


def declared_shape(
    file, key: str, row: tuple | None, rows: int | None = None, dtype: str | None = None
) -> tuple:
    """The declared shape of the dataset ``key``, without reading it; RefusedFile unless it is a
    dataset of ``rows`` rows (when given) of shape ``row`` (None entries: any size; None: any
    shape) and, when ``dtype`` is given, of a plain dtype of that kind ("f": any float) or that
    exact type ("u1"): no string, compound, enum or reference, whose values no reader expects."""
    try:
        dataset = file.get(key)
        shape = getattr(dataset, "shape", None)  # groups and named types have none
    except (KeyError, TypeError, ValueError):  # a path through a dataset
        shape = None
    if not shape:
        raise RefusedFile(f"{key}: missing or not an array with a row per step")
    if dtype is not None and not _plain(dataset.dtype, dtype):
        raise RefusedFile(f"{key}: dtype {dataset.dtype}, not {_DTYPE_NAMES.get(dtype, dtype)}")
    if row is not None and (
        len(shape) != 1 + len(row)
        or any(want not in (None, got) for want, got in zip(row, shape[1:], strict=True))
    ):
        raise RefusedFile(f"{key}: shape {shape}, not rows of {row}")
    if rows is not None and shape[0] != rows:
        raise RefusedFile(f"{key}: {shape[0]} rows, actions have {rows}")
    return shape


_DTYPE_NAMES = {"f": "floating point", "u1": "uint8", "u2": "uint16", "fiu": "numbers"}


def _plain(found, wanted: str) -> bool:
    """Whether numpy dtype ``found`` (a dataset's) is a plain one of ``wanted``: kinds ("fiu")
    or one exact type ("u1")."""
    if found.fields is not None or found.subdtype is not None or found.metadata:
        return False  # compound, array-of or h5py's enum / string / reference special types
    if len(wanted) == 2 and wanted[1].isdigit():
        return found.kind == wanted[0] and found.itemsize == int(wanted[1])
    return found.kind in wanted
