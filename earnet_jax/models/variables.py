"""Model variable trees (`{"params", "batch_stats"}`) assembled from imported weights."""


def with_encoder(found, variables=None):
    """Encoder variables from imported arrays `{(collection, path tuple): array}`.

    Returns `{"params", "batch_stats"}` of the encoder alone, or, with
    `variables` (a whole EARNet's), those variables with the encoder replaced.
    """
    encoder = {"params": {}, "batch_stats": {}}
    for (collection, path), array in found.items():
        node = encoder[collection]
        for name in path[:-1]:
            node = node.setdefault(name, {})
        node[path[-1]] = array
    if variables is None:
        return encoder
    out = dict(variables)
    for collection in ("params", "batch_stats"):
        out[collection] = {**variables[collection], "encoder": encoder[collection]}
    return out
