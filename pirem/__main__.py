from pirem.train import main
import sys

sys.exit(main())
