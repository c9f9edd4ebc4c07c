"""``python -m completion.train``: train the shape-completion network (see
:mod:`completion.train.trainer`)."""

from completion.train.trainer import main

if __name__ == "__main__":
    main()
