from common.node import run
from services.driver.node import main

run(main, "driver")
