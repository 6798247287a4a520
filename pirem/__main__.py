import sys

from pirem.train import main

sys.exit(main())
