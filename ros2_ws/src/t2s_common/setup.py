from glob import glob

from setuptools import find_packages, setup

package_name = 't2s_common'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml') + glob('config/*.xml')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='T2S-MPC developers',
    maintainer_email='dev@t2s-mpc.invalid',
    description=('Shared ROS-free core of the T2S-MPC stack: plant model, disturbances, references, '
                 'residual network, method sets, ROS adapters.'),
    license='Apache-2.0',
    entry_points={
        'console_scripts': [

        ],
    },
)
