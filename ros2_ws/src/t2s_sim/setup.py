from glob import glob

from setuptools import find_packages, setup

package_name = 't2s_sim'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='T2S-MPC developers',
    maintainer_email='dev@t2s-mpc.invalid',
    description='PyBullet planar-quadrotor simulator node with time-varying disturbances.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'sim_node = t2s_sim.sim_node:main'
        ],
    },
)
