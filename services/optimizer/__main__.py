from grasp_stabilizer.services.optimizer.service.node import main

main()
